"""Raw Modbus TCP bytes of the collimator, both ways, written from docs/devices-collimator.md.

The driver and the emulator both take the register map from `drivers/collimator_registers.py`,
so a wrong map there would pass every round-trip test. Here the expected bytes come from the
documented default map instead (in the spirit of PyMeasure's `expected_protocol`):
- driver -> device: `ModbusCollimator` talks to a scripted peer on 127.0.0.1 that checks each
  request ADU byte for byte and plays the scripted reply;
- device -> client: a raw socket sends hand-written requests to the emulator's real Modbus TCP
  server and checks each reply ADU byte for byte; a few RTU frames (unit id + PDU + CRC) go
  through its pty null-modem the same way.

A Modbus TCP ADU is the MBAP header (transaction id, protocol id 0, length = the bytes that
follow it, unit id) and the PDU (function code + data), big-endian. Function codes: 3 read
holding registers, 4 read input registers, 6 write single register, 16 write multiple
registers; an exception reply is the function code + 0x80 and the exception code. pymodbus'
client numbers its transactions from 1 on each new client, which the driver scripts rely on.
"""

from __future__ import annotations

import socket
import threading

import pytest
import serial

from drivers.modbus_collimator import ModbusCollimator
from sim_backend.clock import SimClock
from sim_backend.collimator_emulator import CollimatorEmulator
from station.errors import DeviceFault

TIMEOUT_S = 1.0


def hexbytes(text: str) -> bytes:
    return bytes.fromhex(text)


def ascii_regs(text: str) -> str:
    """Hex of an identity string: 8 registers, 2 characters each, high byte first, NUL-padded."""
    return text.encode("ascii").ljust(16, b"\0").hex()


# The documented default identity of the emulator (docs/devices-collimator.md, Driver).
IDENTITY_HEX = "".join(ascii_regs(s) for s in ("SimOptics", "COL-SIM-1", "SIM-0001", "1.0.0"))


def read_adu(conn: socket.socket) -> bytes:
    """One Modbus TCP ADU: the 6-byte MBAP prefix, then as many bytes as its length field says."""
    head = _read_exactly(conn, 6)
    return head + _read_exactly(conn, int.from_bytes(head[4:6], "big"))


def _read_exactly(conn: socket.socket, n: int) -> bytes:
    data = bytearray()
    while len(data) < n:
        chunk = conn.recv(n - len(data))
        if not chunk:
            raise ConnectionError(f"peer closed after {bytes(data).hex(' ')}")
        data += chunk
    return bytes(data)


class ScriptedModbusPeer:
    """A Modbus TCP device on 127.0.0.1 playing (expected request, reply) pairs to one client.

    A request that differs from the script is recorded and the connection closed (the driver
    then fails); `received` holds every request read. The thread ends by itself.
    """

    def __init__(self, script: list[tuple[str, str]]) -> None:
        self.script = [(hexbytes(req), hexbytes(rep)) for req, rep in script]
        self.received: list[bytes] = []
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(TIMEOUT_S)
        self.port = self._listener.getsockname()[1]
        self._thread = threading.Thread(target=self._play, daemon=True)
        self._thread.start()

    def _play(self) -> None:
        with self._listener:
            conn, _ = self._listener.accept()
        with conn:
            conn.settimeout(TIMEOUT_S)
            for expected, reply in self.script:
                request = read_adu(conn)
                self.received.append(request)
                if request != expected:
                    return
                conn.sendall(reply)

    def check(self) -> None:
        """Every scripted request arrived, byte for byte."""
        self._thread.join(timeout=2 * TIMEOUT_S)
        assert not self._thread.is_alive()
        got = [r.hex(" ") for r in self.received]
        assert got == [req.hex(" ") for req, _ in self.script]


def scripted(script: list[tuple[str, str]]) -> tuple[ModbusCollimator, ScriptedModbusPeer]:
    peer = ScriptedModbusPeer(script)
    collimator = ModbusCollimator.tcp(port=peer.port, unit_id=1, timeout_s=TIMEOUT_S)
    collimator.connect()
    return collimator, peer


# MBAP: tid | proto 0000 | length | unit 01; then the PDU.
STATUS_REQUEST = "0001 0000 0006 01  04 0000 0005"  # input registers 0-4 in one request
# status 0x21 = ready (bit 0) + lamp on (bit 5); intensity 8000 x 1e-4 = 0.8;
# temperature 284 x 0.1 = 28.4 degC; lamp hours [0x0000, 0x04B0] = 1200 x 0.1 h = 120 h
STATUS_REPLY = "0001 0000 000d 01  04 0a 0021 1f40 011c 0000 04b0"


# ------------------------------------------------------------------ driver -> device bytes


def test_driver_identify_reads_the_four_identity_strings_in_one_request() -> None:
    collimator, peer = scripted(
        [("0001 0000 0006 01  04 0010 0020", "0001 0000 0043 01  04 40" + IDENTITY_HEX)]
    )
    assert collimator.identify() == "SimOptics COL-SIM-1 serial SIM-0001 firmware 1.0.0"
    collimator.close()
    peer.check()


def test_driver_status_reads_input_registers_0_to_4() -> None:
    collimator, peer = scripted([(STATUS_REQUEST, STATUS_REPLY)])
    status = collimator.status()
    collimator.close()
    peer.check()
    assert status.ready and not status.warming_up and not status.shutter_open
    assert not status.lamp_fault and not status.over_temperature
    assert status.intensity == pytest.approx(0.8)
    assert status.temperature_c == pytest.approx(28.4)
    assert status.lamp_hours == pytest.approx(120.0)


def test_driver_status_decodes_signed_temperature_and_the_high_lamp_hours_word() -> None:
    # status 0x1c = lamp fault (2) + over-temperature (3) + shutter open (4);
    # temperature 0xff9c = -100 counts = -10.0 degC; lamp hours 0x000aae60 = 700000 x 0.1 h
    reply = "0001 0000 000d 01  04 0a 001c 0000 ff9c 000a ae60"
    collimator, peer = scripted([(STATUS_REQUEST, reply)])
    status = collimator.status()
    collimator.close()
    peer.check()
    assert status.lamp_fault and status.over_temperature and status.shutter_open
    assert not status.ready
    assert status.temperature_c == pytest.approx(-10.0)
    assert status.lamp_hours == pytest.approx(70000.0)


def test_driver_set_intensity_writes_holding_register_0() -> None:
    # 0.8 / 1e-4 = 8000 = 0x1f40; function 6 replies with an echo of the request
    request = "0001 0000 0006 01  06 0000 1f40"
    collimator, peer = scripted([(request, request)])
    collimator.set_intensity(0.8)
    collimator.close()
    peer.check()


def test_driver_setpoint_and_intensity_reads() -> None:
    collimator, peer = scripted(
        [
            ("0001 0000 0006 01  03 0000 0001", "0001 0000 0005 01  03 02 1388"),
            ("0002 0000 0006 01  04 0001 0001", "0002 0000 0005 01  04 02 2710"),
        ]
    )
    assert collimator.setpoint() == pytest.approx(0.5)  # holding 0: 5000 counts
    assert collimator.intensity() == pytest.approx(1.0)  # input 1: 10000 counts
    collimator.close()
    peer.check()


def test_driver_shutter_lamp_and_fault_reset_commands() -> None:
    open_ = "0002 0000 0006 01  06 0001 0001"  # shutter_command = 1 opens
    close = "0003 0000 0006 01  06 0001 0000"  # 0 closes
    lamp_off = "0004 0000 0006 01  06 0002 0000"
    lamp_on = "0005 0000 0006 01  06 0002 0001"
    reset = "0006 0000 0006 01  06 0003 0001"  # fault_reset_value = 1
    collimator, peer = scripted(
        [
            (STATUS_REQUEST, STATUS_REPLY),  # open_shutter checks for faults first
            (open_, open_),
            (close, close),
            (lamp_off, lamp_off),
            (lamp_on, lamp_on),
            (reset, reset),
        ]
    )
    collimator.open_shutter()
    collimator.close_shutter()
    collimator.set_lamp(False)
    collimator.set_lamp(True)
    collimator.reset_faults()
    collimator.close()
    peer.check()


def test_driver_maps_an_exception_reply_to_device_fault() -> None:
    # function 4 + 0x80, exception 2 (illegal data address)
    collimator, peer = scripted([(STATUS_REQUEST, "0001 0000 0003 01  84 02")])
    with pytest.raises(DeviceFault) as info:
        collimator.status()
    collimator.close()
    peer.check()
    assert info.value.code == 2
    assert "illegal data address" in str(info.value)


# ------------------------------------------------------------------ emulator replies


class RawClient:
    """A raw socket to an emulator's Modbus TCP server: `raw(request hex) -> reply hex`."""

    def __init__(self, emulator: CollimatorEmulator) -> None:
        self.emulator = emulator
        self.conn = socket.create_connection(("127.0.0.1", emulator.serve_tcp(0)), TIMEOUT_S)

    def __call__(self, request: str) -> str:
        self.conn.sendall(hexbytes(request))
        return read_adu(self.conn).hex(" ")


@pytest.fixture
def raw():
    """An emulator without warm-up or lag (exact read-backs): lamp on, 100 %, shutter closed."""
    emulator = CollimatorEmulator(SimClock(1.0), warmup_s=0.0, settle_time_constant_s=0.0)
    client = RawClient(emulator)
    yield client
    client.conn.close()
    emulator.stop()


def h(text: str) -> str:
    """Hand-written hex in the form the fixture returns."""
    return hexbytes(text).hex(" ")


def test_emulator_identity_registers(raw) -> None:
    reply = raw("0007 0000 0006 01  04 0010 0020")
    assert reply == h("0007 0000 0043 01  04 40" + IDENTITY_HEX)


def test_emulator_status_intensity_and_readbacks(raw) -> None:
    # ready + lamp on; 100 % = 10000 = 0x2710; 22 + 8 x 1.0 = 30.0 degC = 300 = 0x012c; 120 h
    assert raw("0001 0000 0006 01  04 0000 0005") == h(
        "0001 0000 000d 01  04 0a 0021 2710 012c 0000 04b0"
    )
    assert raw("0002 0000 0006 01  06 0000 1f40") == h("0002 0000 0006 01  06 0000 1f40")
    # 80 %: 22 + 8 x 0.8 = 28.4 degC = 284 = 0x011c (the doc's transcript example)
    assert raw("0003 0000 0006 01  04 0000 0005") == h(
        "0003 0000 000d 01  04 0a 0021 1f40 011c 0000 04b0"
    )
    # holding 0-3: set-point 8000, shutter closed 0, lamp on 1, fault reset reads 0
    assert raw("0004 0000 0006 01  03 0000 0004") == h(
        "0004 0000 000b 01  03 08 1f40 0000 0001 0000"
    )


def test_emulator_shutter_and_lamp(raw) -> None:
    assert raw("0001 0000 0006 01  06 0001 0001") == h("0001 0000 0006 01  06 0001 0001")
    # status 0x31 = ready + shutter open (bit 4) + lamp on
    assert raw("0002 0000 0006 01  04 0000 0001") == h("0002 0000 0005 01  04 02 0031")
    assert raw.emulator.optical_state() == (True, pytest.approx(1.0))
    assert raw("0003 0000 0006 01  06 0001 0000") == h("0003 0000 0006 01  06 0001 0000")
    assert raw("0004 0000 0006 01  06 0002 0000") == h("0004 0000 0006 01  06 0002 0000")
    # lamp off: status 0, intensity 0, temperature 22.0 degC = 220 = 0x00dc
    assert raw("0005 0000 0006 01  04 0000 0003") == h("0005 0000 0009 01  04 06 0000 0000 00dc")
    assert raw.emulator.optical_state() == (False, 0.0)


def test_emulator_write_multiple_registers(raw) -> None:
    # function 16: address 0, 2 registers, 4 bytes: set-point 5000 (50 %), shutter open
    assert raw("0a0b 0000 000b 01  10 0000 0002 04 1388 0001") == h(
        "0a0b 0000 0006 01  10 0000 0002"
    )
    assert raw("0a0c 0000 0006 01  03 0000 0002") == h("0a0c 0000 0007 01  03 04 1388 0001")


@pytest.mark.parametrize(
    ("request_hex", "reply_hex"),
    [
        # set-point 10001 counts > 100 %: exception 3 (illegal data value)
        ("0001 0000 0006 01  06 0000 2711", "0001 0000 0003 01  86 03"),
        # shutter command 2 is neither open (1) nor closed (0): exception 3
        ("0001 0000 0006 01  06 0001 0002", "0001 0000 0003 01  86 03"),
        # input register 5 is outside the map: exception 2 (illegal data address)
        ("0001 0000 0006 01  04 0005 0001", "0001 0000 0003 01  84 02"),
        # holding register 4 is outside the map: exception 2
        ("0001 0000 0006 01  06 0004 0001", "0001 0000 0003 01  86 02"),
    ],
    ids=["setpoint-above-full-scale", "bad-shutter-value", "unmapped-input", "unmapped-holding"],
)
def test_emulator_exception_replies(raw, request_hex, reply_hex) -> None:
    assert raw(request_hex) == h(reply_hex)
    # the refused request changed nothing: set-point 100 %, shutter closed
    assert raw("0002 0000 0006 01  03 0000 0002") == h("0002 0000 0007 01  03 04 2710 0000")


def test_emulator_injected_exception(raw) -> None:
    raw.emulator.inject("exception", code=4)
    assert raw("0001 0000 0006 01  04 0000 0005") == h("0001 0000 0003 01  84 04")
    raw.emulator.clear_faults()
    assert raw("0002 0000 0006 01  04 0000 0001") == h("0002 0000 0005 01  04 02 0021")


# ------------------------------------------------------------------ emulator over RTU (pty)


def crc16_modbus(frame: bytes) -> bytes:
    """Modbus RTU CRC (polynomial 0xA001 reflected, start 0xFFFF), low byte first."""
    crc = 0xFFFF
    for byte in frame:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc.to_bytes(2, "little")


def test_crc_matches_the_published_example() -> None:
    # Modbus over serial line guide: read holding register 0 of unit 1 is 01 03 00 00 00 01 84 0A
    assert crc16_modbus(hexbytes("01 03 0000 0001")) == hexbytes("84 0a")


def test_emulator_rtu_frames_over_the_pty_null_modem() -> None:
    """RTU ADU = unit id + PDU + CRC; same replies as over TCP, through the pty bridge."""
    emulator = CollimatorEmulator(SimClock(1.0), warmup_s=0.0, settle_time_constant_s=0.0)
    try:
        port = serial.Serial(emulator.serve_rtu(), baudrate=19200, timeout=TIMEOUT_S)
        with port:
            for request, reply in [
                ("01 04 0000 0005", "01 04 0a 0021 2710 012c 0000 04b0"),
                ("01 06 0000 1f40", "01 06 0000 1f40"),
                ("01 03 0000 0001", "01 03 02 1f40"),
                ("01 06 0000 2711", "01 86 03"),
            ]:
                frame = hexbytes(request)
                port.write(frame + crc16_modbus(frame))
                expected = hexbytes(reply) + crc16_modbus(hexbytes(reply))
                assert port.read(len(expected)).hex(" ") == expected.hex(" ")
    finally:
        emulator.stop()
