"""Emulated collimator light source: a real Modbus server (TCP on 127.0.0.1, RTU on a pty).

The emulator serves the register map of `drivers.collimator_registers.RegisterMap`
from a pymodbus server running in a background thread with its own asyncio loop,
so the real `ModbusCollimator` driver talks to it over real sockets or a serial line.

Model (simulated seconds on `SimClock`)
- The lamp warms up for `warmup_s` after it is switched on: status "warming up" and an
  emitted output ramping linearly from 0 to the set-point level.
- The level follows the set-point with a first-order lag (`settle_time_constant_s`).
- Optional slow drift: relative output change of amplitude `drift_fraction`
  (three sinusoids, periods from `drift_period_s`, phases keyed by `seed`).
- Temperature = ambient + heating x emitted fraction; lamp hours grow while the lamp is on.
- Faults: ``inject("lamp_fault")``, ``inject("over_temperature")`` (both latch, switch the
  lamp off, cleared by the fault-reset register or `clear_faults`), ``inject("no_reply")``
  (requests are read and ignored), ``inject("exception", code=4)`` (every request gets a
  Modbus exception reply).

`optical_state(t_sim)` tells the simulated bench what light leaves the collimator.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
from dataclasses import dataclass

import numpy as np
from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.collimator_registers import RegisterMap, encode_string
from sim_backend.clock import SimClock
from sim_backend.pty_link import PtyNullModem
from sim_backend.served import Served

logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

FAULTS: tuple[str, ...] = ("lamp_fault", "over_temperature", "no_reply", "exception")
_FC_READ_HOLDING = 3
_FC_READ_INPUT = 4
_FC_WRITES = (6, 16, 23)
_OVER_TEMPERATURE_C = 85.0
_START_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class EmulatorIdentity:
    """Identity strings served in the identity input registers."""

    vendor: str = "SimOptics"
    model: str = "COL-SIM-1"
    serial_number: str = "SIM-0001"
    firmware: str = "1.0.0"


class CollimatorEmulator(Served):
    """A Modbus collimator light source on simulated time. Thread-safe; context manager.

    `warmup_s` and `settle_time_constant_s` are simulated seconds (0: no lag); `drift_fraction` is
    the relative amplitude of the slow output drift (0: none).
    """

    def __init__(
        self,
        clock: SimClock,
        warmup_s: float = 30.0,
        settle_time_constant_s: float = 0.2,
        register_map: RegisterMap | None = None,
        unit_id: int = 1,
        seed: int = 0,
        *,
        drift_fraction: float = 0.0,
        drift_period_s: float = 600.0,
        ready_tolerance: float = 0.002,
        ambient_c: float = 22.0,
        heating_c: float = 8.0,
        lamp_hours_start_h: float = 120.0,
        lamp_on: bool = True,
        identity: EmulatorIdentity | None = None,
    ) -> None:
        if warmup_s < 0 or settle_time_constant_s < 0:
            raise ValueError("warmup_s and settle_time_constant_s must be >= 0")
        self.clock = clock
        self.warmup_s = float(warmup_s)
        self.tau_s = float(settle_time_constant_s)
        self.map = register_map or RegisterMap()
        self.unit_id = unit_id
        self.drift_fraction = float(drift_fraction)
        self.ready_tolerance = float(ready_tolerance)
        self.ambient_c = float(ambient_c)
        self.heating_c = float(heating_c)
        rng = np.random.default_rng(np.random.SeedSequence(seed))
        self._drift_periods_s = drift_period_s * np.array([1.0, 0.37, 0.13])
        self._drift_phases = rng.uniform(0.0, 2.0 * math.pi, size=3)
        self._identity_regs = self._identity_registers(identity or EmulatorIdentity())

        self._lock = threading.Lock()
        t_now = clock.now()
        self._setpoint = 1.0
        self._shutter_open = False
        self._lamp_on = False
        self._lamp_on_since = t_now
        self._hours_s = lamp_hours_start_h * 3600.0
        self._segment = (t_now, 0.0)  # (t0, level at t0) of the first-order lag
        self._lamp_fault = False
        self._over_temperature = False
        self._no_reply = False
        self._exception_code: int | None = None
        self.replies_sent = 0
        if lamp_on:
            self._switch_lamp(True, t_now)

        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._servers: list[ModbusTcpServer | ModbusSerialServer] = []
        self._modems: list[PtyNullModem] = []

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start the background asyncio loop (servers are added by `serve_tcp`/`serve_rtu`)."""
        if self._loop is not None:
            return
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="collimator-emulator", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Shut every server, join the loop thread, close ports and pty fds."""
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        for server in self._servers:
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(server.shutdown(), loop).result(_START_TIMEOUT_S)
        self._servers.clear()
        asyncio.run_coroutine_threadsafe(self._cancel_tasks(), loop).result(_START_TIMEOUT_S)
        loop.call_soon_threadsafe(loop.stop)
        thread.join()
        loop.close()
        self._loop = self._thread = None
        for modem in self._modems:
            modem.close()
        self._modems.clear()

    def serve_tcp(self, port: int = 0) -> int:
        """Serve Modbus TCP on 127.0.0.1:`port` (0: a free port); returns the real port."""
        server = self._run(self._start_tcp(port))
        return int(server.transport.sockets[0].getsockname()[1])

    def serve_rtu(self, baudrate: int = 19200) -> str:
        """Serve Modbus RTU on a pty null-modem; returns the path the client opens."""
        modem = PtyNullModem()
        self._modems.append(modem)
        self._run(self._start_rtu(modem.server_path, baudrate))
        return modem.client_path

    def _run(self, coro):
        self.start()
        assert self._loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(_START_TIMEOUT_S)

    async def _start_tcp(self, port: int) -> ModbusTcpServer:
        server = ModbusTcpServer(
            self._device(), address=("127.0.0.1", port), trace_packet=self._trace_packet
        )
        await server.serve_forever(background=True)
        self._servers.append(server)
        return server

    async def _start_rtu(self, path: str, baudrate: int) -> ModbusSerialServer:
        server = ModbusSerialServer(
            self._device(),
            framer=FramerType.RTU,
            port=path,
            baudrate=baudrate,
            trace_packet=self._trace_packet,
        )
        await server.serve_forever(background=True)
        self._servers.append(server)
        return server

    @staticmethod
    async def _cancel_tasks() -> None:
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    # ---------------------------------------------------------------- faults
    def inject(self, fault: str, code: int = 4) -> None:
        """Inject a fault: one of `FAULTS`; `code` is the Modbus exception code of "exception"."""
        t_now = self.clock.now()
        with self._lock:
            if fault == "lamp_fault":
                self._lamp_fault = True
                self._switch_lamp(False, t_now)
            elif fault == "over_temperature":
                self._over_temperature = True
                self._switch_lamp(False, t_now)
            elif fault == "no_reply":
                self._no_reply = True
            elif fault == "exception":
                self._exception_code = int(ExcCodes(code))
            else:
                raise ValueError(f"unknown fault {fault!r}; known: {', '.join(FAULTS)}")

    def clear_faults(self) -> None:
        """Clear every injected fault (the lamp stays off until switched on again)."""
        with self._lock:
            self._lamp_fault = self._over_temperature = self._no_reply = False
            self._exception_code = None

    # ---------------------------------------------------------------- bench query
    def optical_state(self, t_sim: float | None = None) -> tuple[bool, float]:
        """(shutter open, emitted intensity fraction) at simulated time `t_sim` (default now).

        The emitted fraction is what the lamp gives behind the shutter: 0 when the lamp is
        off or faulty, ramping during warm-up, lagging set-point changes.
        """
        t = self.clock.now() if t_sim is None else float(t_sim)
        with self._lock:
            return self._shutter_open, self._emitted(t)

    # ---------------------------------------------------------------- model (lock held)
    def _switch_lamp(self, on: bool, t: float) -> None:
        if on == self._lamp_on:
            return
        if on:
            self._lamp_on_since = t
            self._segment = (t, 0.0)
        else:
            self._hours_s += max(0.0, t - self._lamp_on_since)
        self._lamp_on = on

    def _level(self, t: float) -> float:
        t0, level0 = self._segment
        if self.tau_s == 0:
            return self._setpoint
        return self._setpoint + (level0 - self._setpoint) * math.exp(-max(0.0, t - t0) / self.tau_s)

    def _warm_fraction(self, t: float) -> float:
        if self.warmup_s == 0:
            return 1.0
        return min(1.0, max(0.0, t - self._lamp_on_since) / self.warmup_s)

    def _drift(self, t: float) -> float:
        if self.drift_fraction == 0:
            return 1.0
        terms = np.sin(2.0 * math.pi * t / self._drift_periods_s + self._drift_phases)
        return 1.0 + self.drift_fraction * float(terms.sum()) / 3.0

    def _emitted(self, t: float) -> float:
        if not self._lamp_on or self._lamp_fault or self._over_temperature:
            return 0.0
        return min(1.0, max(0.0, self._level(t) * self._warm_fraction(t) * self._drift(t)))

    def _flags(self, t: float) -> dict[str, bool]:
        lamp_ok = self._lamp_on and not (self._lamp_fault or self._over_temperature)
        warming = lamp_ok and self._warm_fraction(t) < 1.0
        settled = abs(self._level(t) - self._setpoint) <= self.ready_tolerance
        return {
            "ready": lamp_ok and not warming and settled,
            "warming_up": warming,
            "lamp_fault": self._lamp_fault,
            "over_temperature": self._over_temperature,
            "shutter_open": self._shutter_open,
            "lamp_on": self._lamp_on,
        }

    def _temperature_c(self, t: float) -> float:
        if self._over_temperature:
            return _OVER_TEMPERATURE_C
        return self.ambient_c + self.heating_c * self._emitted(t)

    def _lamp_hours_h(self, t: float) -> float:
        on_s = max(0.0, t - self._lamp_on_since) if self._lamp_on else 0.0
        return (self._hours_s + on_s) / 3600.0

    # ---------------------------------------------------------------- Modbus side
    def _identity_registers(self, identity: EmulatorIdentity) -> dict[int, int]:
        n = self.map.identity_length_regs
        regs: dict[int, int] = {}
        if n == 0:
            return regs
        for key in ("vendor", "model", "serial_number", "firmware"):
            for i, value in enumerate(encode_string(getattr(identity, key)[: 2 * n], n)):
                regs[getattr(self.map, key) + i] = value
        return regs

    def _device(self) -> SimDevice:
        holding = [
            SimData(address, count=count, values=0, datatype=DataType.REGISTERS)
            for address, count in self.map.holding_spans().values()
        ]
        inputs = [
            SimData(address, count=count, values=0, datatype=DataType.REGISTERS)
            for address, count in self.map.input_spans().values()
        ]
        bits = [SimData(0, count=1, values=False, datatype=DataType.BITS)]
        return SimDevice(
            id=self.unit_id, simdata=(bits, list(bits), holding, inputs), action=self._action
        )

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            return data
        if self._no_reply:
            return b""
        self.replies_sent += 1
        return data

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        """Called by pymodbus before each table access; refreshes or applies registers."""
        t = self.clock.now()
        with self._lock:
            if self._no_reply:
                return ExcCodes.DEVICE_FAILURE  # never sent: `_trace_packet` drops replies
            if self._exception_code is not None:
                return ExcCodes(self._exception_code)
            if function_code in _FC_WRITES and values is not None:
                return self._apply_writes(address, [int(v) for v in values], t)
            if function_code == _FC_READ_HOLDING:
                self._fill(registers, start_address, self._holding_values())
            elif function_code == _FC_READ_INPUT:
                self._fill(registers, start_address, self._input_values(t))
        return None

    @staticmethod
    def _fill(registers: list[int], start_address: int, values: dict[int, int]) -> None:
        for address, value in values.items():
            registers[address - start_address] = value

    def _holding_values(self) -> dict[int, int]:
        m = self.map
        return {
            m.intensity_setpoint: m.intensity_to_counts(self._setpoint),
            m.shutter_command: m.shutter_open_value
            if self._shutter_open
            else m.shutter_closed_value,
            m.lamp_command: m.lamp_on_value if self._lamp_on else m.lamp_off_value,
            m.fault_reset: 0,
        }

    def _input_values(self, t: float) -> dict[int, int]:
        m = self.map
        values = dict(self._identity_regs)
        values[m.status_word] = m.encode_status(**self._flags(t))
        values[m.intensity_readback] = min(0xFFFF, m.intensity_to_counts(self._emitted(t)))
        values[m.temperature] = m.temperature_c_to_counts(self._temperature_c(t))
        hours_regs = m.lamp_hours_to_regs(self._lamp_hours_h(t))
        values[m.lamp_hours] = hours_regs[0]
        values[m.lamp_hours + 1] = hours_regs[1]
        return values

    def _apply_writes(self, address: int, values: list[int], t: float) -> ExcCodes | None:
        """Validate then apply holding-register writes; `ILLEGAL_VALUE` for a bad value."""
        m = self.map
        full_scale_counts = m.intensity_to_counts(1.0)
        allowed = {
            m.intensity_setpoint: range(full_scale_counts + 1),
            m.shutter_command: (m.shutter_open_value, m.shutter_closed_value),
            m.lamp_command: (m.lamp_on_value, m.lamp_off_value),
            m.fault_reset: (0, m.fault_reset_value),
        }
        writes = dict(zip(range(address, address + len(values)), values, strict=True))
        if any(value not in allowed[addr] for addr, value in writes.items()):
            return ExcCodes.ILLEGAL_VALUE
        for addr, value in writes.items():
            if addr == m.intensity_setpoint:
                self._segment = (t, self._level(t))
                self._setpoint = m.counts_to_intensity(value)
            elif addr == m.shutter_command:
                self._shutter_open = value == m.shutter_open_value
            elif addr == m.lamp_command:
                self._switch_lamp(value == m.lamp_on_value, t)
            elif value == m.fault_reset_value:
                self._lamp_fault = self._over_temperature = False
        return None
