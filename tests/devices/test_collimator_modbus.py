"""The Modbus collimator driver against the emulator over real TCP (127.0.0.1) and RTU (pty)."""

from __future__ import annotations

import math
import re
import socket
import time

import pytest

from drivers.collimator_registers import RegisterMap
from drivers.modbus_collimator import ModbusCollimator
from sim_backend.clock import SimClock
from sim_backend.collimator_emulator import CollimatorEmulator
from station.devices import Collimator
from station.errors import (
    DeviceError,
    DeviceFault,
    DeviceNotConnected,
    DeviceTimeout,
    ProtocolError,
)

TIME_SCALE = 1000.0  # 30 s of simulated warm-up = 30 ms of test time
TIMEOUT_S = 0.3
MARGIN_S = 0.25
LINE = re.compile(
    r"^\d{4}-\d\d-\d\dT\S+ (read_holding_registers|read_input_registers|write_register) "
    r"unit=\d+ addr=\d+ (count=\d+|values=\[\d+\]) -> .+$"
)


def make_collimator(emulator: CollimatorEmulator, link: str, **kwargs) -> ModbusCollimator:
    kwargs.setdefault("timeout_s", TIMEOUT_S)
    if link == "tcp":
        return ModbusCollimator.tcp(port=emulator.serve_tcp(), **kwargs)
    return ModbusCollimator.rtu(port=emulator.serve_rtu(), **kwargs)


@pytest.fixture
def emulator():
    with CollimatorEmulator(SimClock(TIME_SCALE), warmup_s=30.0) as emu:
        yield emu


@pytest.fixture(params=["tcp", "rtu"])
def link(request) -> str:
    return request.param


@pytest.fixture
def collimator(emulator, link):
    col = make_collimator(emulator, link)
    col.connect()
    yield col
    col.close()


def test_is_a_collimator(collimator):
    assert isinstance(collimator, Collimator)


def _identified_and_lit(col, intensity: float):
    """Check the emulator's identity, set `intensity` (0..1), wait until ready and open the
    shutter; the status then."""
    assert col.identify() == "SimOptics COL-SIM-1 serial SIM-0001 firmware 1.0.0"
    col.set_intensity(intensity)
    col.wait_ready(timeout_s=2.0)
    col.open_shutter()
    return col.status()


def test_transcript_session(emulator, link):
    lines: list[str] = []
    col = make_collimator(emulator, link, transcript=lines.append)
    with col:
        status = _identified_and_lit(col, 0.25)
        assert status.ready and status.shutter_open and not status.warming_up
        assert status.intensity == pytest.approx(0.25, abs=2e-3)
        assert 20.0 < status.temperature_c < 40.0
        assert status.lamp_hours == pytest.approx(120.0, abs=0.2)
        assert col.intensity() == pytest.approx(0.25, abs=2e-3)
        assert col.setpoint() == pytest.approx(0.25)
        shutter_open, emitted = emulator.optical_state()
        assert shutter_open and emitted == pytest.approx(0.25, abs=2e-3)
        col.close_shutter()
        assert not col.status().shutter_open
        assert emulator.optical_state()[0] is False
    assert all(LINE.match(line) for line in lines), lines
    assert any("write_register unit=1 addr=0 values=[2500] -> ok" in line for line in lines)
    assert any("write_register unit=1 addr=1 values=[1] -> ok" in line for line in lines)
    assert any(re.search(r"read_input_registers unit=1 addr=0 count=5 -> \[", ln) for ln in lines)


def test_transcript_to_a_file(emulator, tmp_path):
    path = tmp_path / "collimator.log"
    with make_collimator(emulator, "tcp", transcript=path) as col:
        col.set_intensity(0.5)
        emulator.inject("exception", code=6)
        with pytest.raises(DeviceFault):
            col.status()
    text = path.read_text().splitlines()
    assert len(text) == 2
    assert text[0].endswith("values=[5000] -> ok")
    assert text[1].endswith("-> exception 6 (device busy)")


def test_warm_up_reported_then_ready(link):
    with CollimatorEmulator(SimClock(100.0), warmup_s=30.0) as emu:  # 0.3 s real warm-up
        with make_collimator(emu, link) as col:
            status = col.status()
            assert status.warming_up and not status.ready
            assert status.intensity < 0.9
            t0 = time.monotonic()
            col.wait_ready(timeout_s=3.0)
            assert time.monotonic() - t0 < 1.0
            assert col.status().ready


def test_wait_ready_switches_the_lamp_on(emulator, collimator):
    collimator.set_lamp(False)
    assert emulator.optical_state()[1] == 0.0
    collimator.wait_ready(timeout_s=2.0)
    assert emulator.optical_state()[1] == pytest.approx(1.0, abs=2e-3)


REMAP = {
    "intensity_setpoint": 100,
    "shutter_command": 105,
    "lamp_command": 101,
    "fault_reset": 110,
    "status_word": 200,
    "intensity_readback": 203,
    "temperature": 210,
    "lamp_hours": 201,
    "vendor": 300,
    "model": 305,
    "serial_number": 310,
    "firmware": 315,
    "identity_length_regs": 5,
    "intensity_scale": 1e-3,
    "temperature_scale_c": 0.01,
    "lamp_hours_scale_h": 1.0,
    "word_order": "little",
    "bit_ready": 15,
    "bit_warming_up": 14,
    "bit_lamp_fault": 0,
    "bit_over_temperature": 1,
    "bit_shutter_open": 8,
    "bit_lamp_on": 9,
    "shutter_open_value": 0x55,
    "shutter_closed_value": 0xAA,
    "fault_reset_value": 7,
}


def test_remapped_register_map_end_to_end(link):
    regs = RegisterMap.from_dict(REMAP)
    emu = CollimatorEmulator(
        SimClock(TIME_SCALE), warmup_s=30.0, register_map=regs, lamp_hours_start_h=70000.0
    )
    with emu:
        col = make_collimator(emu, link, register_map=regs)
        with col:
            status = _identified_and_lit(col, 0.4)
            assert status.shutter_open and status.ready
            assert status.intensity == pytest.approx(0.4, abs=2e-3)
            assert status.lamp_hours == pytest.approx(70000.0, abs=1.0)  # > 65535 counts
            assert emu.optical_state()[0]
            emu.inject("lamp_fault")
            with pytest.raises(DeviceFault, match="lamp fault"):
                col.wait_ready(timeout_s=1.0)
            assert not emu.optical_state()[0]
            col.reset_faults()
            col.wait_ready(timeout_s=2.0)
        # the default map does not fit this device: illegal address -> check the map
        with make_collimator(emu, link) as wrong:
            with pytest.raises(DeviceFault, match="register map") as info:
                wrong.status()
            assert info.value.code == 2


def test_word_order_on_the_wire(emulator):
    """Lamp hours 70000 h = 700000 counts = 0x000A_AE60: raw registers in both orders."""
    from pymodbus.client import ModbusTcpClient

    for order, expected in (("big", [0x000A, 0xAE60]), ("little", [0xAE60, 0x000A])):
        regs = RegisterMap(word_order=order)
        with CollimatorEmulator(
            SimClock(1.0), register_map=regs, lamp_hours_start_h=70000.0, lamp_on=False
        ) as emu:
            client = ModbusTcpClient("127.0.0.1", port=emu.serve_tcp(), timeout=1.0, retries=0)
            assert client.connect()
            try:
                raw = client.read_input_registers(regs.lamp_hours, count=2, device_id=1)
                assert raw.registers == expected
            finally:
                client.close()


# ------------------------------------------------------------------ faults


def assert_quick(t0: float, limit_s: float) -> None:
    elapsed = time.monotonic() - t0
    assert elapsed <= limit_s + MARGIN_S, f"took {elapsed:.3f} s"


def test_lamp_fault(emulator, collimator):
    collimator.wait_ready(timeout_s=2.0)
    collimator.open_shutter()
    emulator.inject("lamp_fault")
    t0 = time.monotonic()
    with pytest.raises(DeviceFault, match="replace the lamp.*reset_faults") as info:
        collimator.wait_ready(timeout_s=1.0)
    assert_quick(t0, TIMEOUT_S)
    assert info.value.device == "collimator"
    assert emulator.optical_state() == (False, 0.0)
    with pytest.raises(DeviceFault, match="lamp fault"):
        collimator.open_shutter()
    assert emulator.optical_state()[0] is False
    status = collimator.status()
    assert status.lamp_fault and not status.ready
    collimator.reset_faults()
    collimator.wait_ready(timeout_s=2.0)
    collimator.open_shutter()
    assert emulator.optical_state()[0] is True


def test_over_temperature(emulator, collimator):
    collimator.wait_ready(timeout_s=2.0)
    collimator.open_shutter()
    emulator.inject("over_temperature")
    t0 = time.monotonic()
    with pytest.raises(DeviceFault, match=r"over-temperature.*85\.0 degC.*cool"):
        collimator.wait_ready(timeout_s=1.0)
    assert_quick(t0, TIMEOUT_S)
    assert emulator.optical_state() == (False, 0.0)
    with pytest.raises(DeviceFault, match="over-temperature"):
        collimator.open_shutter()
    assert collimator.status().over_temperature
    assert not emulator.optical_state()[0]


def test_no_reply_times_out_within_the_configured_total(emulator, collimator):
    collimator.open_shutter()
    emulator.inject("no_reply")
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"within 0\.3 s.*check power, cable") as info:
        collimator.status()
    assert_quick(t0, TIMEOUT_S)
    assert time.monotonic() - t0 >= TIMEOUT_S * 0.9
    assert info.value.device == "collimator"
    t0 = time.monotonic()
    collimator.safe_state()  # dead link: logs, does not raise
    assert_quick(t0, TIMEOUT_S)
    assert emulator.optical_state()[0] is True  # the link is dead: nothing could close it
    for _ in range(2):  # 4 timeouts in a row: pymodbus drops the connection, the driver recovers
        with pytest.raises(DeviceTimeout):
            collimator.intensity()
    emulator.clear_faults()
    collimator.safe_state()
    assert emulator.optical_state()[0] is False
    assert collimator.status().ready


@pytest.mark.parametrize(
    ("code", "words"),
    [
        (1, "illegal function"),
        (2, "Check the register map"),
        (3, "scale"),
        (4, "front panel"),
        (6, "busy"),
    ],
)
def test_exception_replies_become_device_faults(emulator, collimator, code, words):
    collimator.open_shutter()
    emulator.inject("exception", code=code)
    t0 = time.monotonic()
    with pytest.raises(DeviceFault, match=words) as info:
        collimator.status()
    assert_quick(t0, TIMEOUT_S)
    assert info.value.code == code
    collimator.safe_state()  # refused by the device: logged, not raised
    emulator.clear_faults()
    collimator.safe_state()
    assert emulator.optical_state()[0] is False


def test_wait_ready_timeout(link):
    with CollimatorEmulator(SimClock(1.0), warmup_s=1e6) as emu:
        with make_collimator(emu, link) as col:
            t0 = time.monotonic()
            with pytest.raises(DeviceTimeout, match="warming up after 0.4 s.*longer warm-up"):
                col.wait_ready(timeout_s=0.4)
            assert_quick(t0, 0.4)


def test_device_refuses_an_out_of_scale_set_point(emulator, collimator):
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        collimator.set_intensity(1.5)
    emulator_map = ModbusCollimator.tcp(
        port=emulator.serve_tcp(), register_map=RegisterMap(intensity_scale=2e-5)
    )
    with emulator_map as col:
        with pytest.raises(DeviceFault, match="illegal data value") as info:
            col.set_intensity(0.5)  # 25000 counts > 10000 full scale
        assert info.value.code == 3


def test_impossible_read_backs_are_protocol_errors(emulator, link):
    hot = make_collimator(emulator, link, register_map=RegisterMap(temperature_scale_c=1.0))
    with hot, pytest.raises(ProtocolError, match="temperature_scale_c"):
        hot.status()
    with make_collimator(emulator, link) as col:
        col.set_intensity(0.5)
        col.wait_ready(timeout_s=2.0)
    bright = make_collimator(emulator, link, register_map=RegisterMap(intensity_scale=1e-3))
    with bright:
        with pytest.raises(ProtocolError, match="exceeds 100 %.*intensity_scale"):
            bright.status()
        with pytest.raises(ProtocolError, match="intensity read-back"):
            bright.intensity()


def free_tcp_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_failed_tcp_connection_names_host_and_port():
    port = free_tcp_port()
    col = ModbusCollimator.tcp(port=port, timeout_s=TIMEOUT_S)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=f"127.0.0.1:{port}.*powered"):
        col.connect()
    assert_quick(t0, TIMEOUT_S)
    with pytest.raises(DeviceNotConnected, match="connect"):
        col.status()
    col.safe_state()  # never raises


def test_failed_serial_port_names_the_port(tmp_path):
    path = str(tmp_path / "ttyNOPE")
    with pytest.raises(DeviceError, match=f"RTU {re.escape(path)}"):
        ModbusCollimator.rtu(port=path, timeout_s=TIMEOUT_S).connect()


def test_dead_link_after_emulator_stops(link):
    emu = CollimatorEmulator(SimClock(TIME_SCALE), warmup_s=0.0)
    with emu:
        col = make_collimator(emu, link)
        col.connect()
        col.open_shutter()
    try:
        t0 = time.monotonic()
        with pytest.raises(DeviceError):
            col.status()
        assert_quick(t0, TIMEOUT_S)
        t0 = time.monotonic()
        col.safe_state()
        assert_quick(t0, TIMEOUT_S)
    finally:
        col.close()


# ------------------------------------------------------------------ emulator model


def test_emulator_warm_up_ramp_and_first_order_lag():
    clock = SimClock(1.0)
    with CollimatorEmulator(clock, warmup_s=30.0, settle_time_constant_s=0.2) as emu:
        assert emu.optical_state(15.0)[1] == pytest.approx(0.5, abs=0.01)
        assert emu.optical_state(31.0)[1] == pytest.approx(1.0, abs=1e-6)
    clock = SimClock(100.0)
    with CollimatorEmulator(clock, warmup_s=0.0, settle_time_constant_s=2.0) as emu:
        with ModbusCollimator.tcp(port=emu.serve_tcp()) as col:
            clock.sleep(30.0)  # 15 time constants: settled at full output
            assert emu.optical_state()[1] == pytest.approx(1.0, abs=1e-5)
            t_before = clock.now()
            col.set_intensity(0.2)
            t_after = clock.now()
        for dt in (0.5, 2.0, 6.0):
            emitted = emu.optical_state(t_after + dt)[1]
            # the write landed between t_before and t_after
            hi = 0.2 + 0.8 * math.exp(-dt / 2.0)
            low = 0.2 + 0.8 * math.exp(-(dt + t_after - t_before) / 2.0)
            assert low - 1e-5 <= emitted <= hi + 1e-9


def test_emulator_drift_is_seeded_and_bounded():
    def samples(seed: int) -> list[float]:
        emu = CollimatorEmulator(SimClock(1.0), warmup_s=0.0, drift_fraction=0.01, seed=seed)
        return [emu.optical_state(t)[1] for t in range(10, 4000, 37)]

    a, b, c = samples(1), samples(1), samples(2)
    assert a == b
    assert a != c
    assert all(0.99 - 1e-9 <= v <= 1.0 for v in a)  # output clipped at full scale
    assert max(a) - min(a) > 1e-3  # it does drift
    steady = CollimatorEmulator(SimClock(1.0), warmup_s=0.0)
    assert steady.optical_state(1000.0)[1] == 1.0


def test_emulator_lamp_hours_advance_on_simulated_time():
    with CollimatorEmulator(SimClock(36000.0), warmup_s=0.0) as emu:  # 0.1 s real = 1 h
        with ModbusCollimator.tcp(port=emu.serve_tcp()) as col:
            h0 = col.status().lamp_hours
            time.sleep(0.1)
            h1 = col.status().lamp_hours
    assert 0.9 <= h1 - h0 <= 2.0


def test_emulator_rejects_unknown_faults():
    emu = CollimatorEmulator(SimClock(1.0))
    with pytest.raises(ValueError, match="no_reply"):
        emu.inject("smoke")
    with pytest.raises(ValueError):
        emu.inject("exception", code=9)


def test_emulator_without_lag_follows_the_set_point_at_once():
    with CollimatorEmulator(SimClock(1.0), warmup_s=0.0, settle_time_constant_s=0.0) as emu:
        with ModbusCollimator.tcp(port=emu.serve_tcp()) as col:
            col.set_intensity(0.3)
            assert emu.optical_state()[1] == pytest.approx(0.3)
            assert col.status().ready
