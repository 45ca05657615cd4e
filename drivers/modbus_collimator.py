"""Collimator light source over Modbus TCP or Modbus RTU (pymodbus sync clients).

Implements `station.devices.Collimator` on the register map of
`drivers.collimator_registers.RegisterMap` (default map in docs/devices-collimator.md).

Errors
- Modbus exception reply -> `DeviceFault` (code, meaning, hint naming function and address).
- No reply within `timeout_s` (the TOTAL wait: the client runs with ``retries=0``)
  -> `DeviceTimeout`.
- Failed connection -> `DeviceError` naming host and port (or serial port).
- Impossible read-back (intensity > 100 %, temperature outside -40..150 degC, short reply)
  -> `ProtocolError`.
- Lamp fault / over-temperature in the status word -> `DeviceFault` from `wait_ready` and
  `open_shutter`, after closing the shutter.

Transcript: `transcript` may be a callable taking one line, a writable text file object or a
path (each line appended); it gets one line per transaction:
``<ISO time> <function> unit=<id> addr=<a> <count=n | values=[...]> -> <reply>``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import IO, Any

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.pdu import ExceptionResponse

from drivers.collimator_registers import MODBUS_EXCEPTIONS, RegisterMap, decode_string
from station.devices import CollimatorStatus, DeviceLink
from station.errors import (
    DeviceError,
    DeviceFault,
    DeviceNotConnected,
    DeviceTimeout,
    ProtocolError,
    StationError,
)

logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
log = logging.getLogger(__name__)

DEVICE = "collimator"
TEMPERATURE_RANGE_C: tuple[float, float] = (-40.0, 150.0)
MAX_READ_REGS = 125  # Modbus limit of one read request

Transcript = Callable[[str], None] | IO[str] | str | os.PathLike[str]


class ModbusCollimator(DeviceLink):
    """A collimator lamp and shutter on a Modbus TCP or RTU link. Thread-safe.

    Build with `ModbusCollimator.tcp(...)` or `ModbusCollimator.rtu(...)`. `timeout_s` is the
    total wait for one transaction; `settle_tolerance` (fraction of full output) is how close
    the read-back must be to the set-point for `wait_ready`; `poll_interval_s` is the status
    polling period of `wait_ready` (wall-clock seconds).
    """

    def __init__(
        self,
        client: ModbusTcpClient | ModbusSerialClient,
        endpoint: str,
        unit_id: int = 1,
        timeout_s: float = 1.0,
        register_map: RegisterMap | None = None,
        name: str = "collimator",
        transcript: Transcript | None = None,
        settle_tolerance: float = 0.01,
        poll_interval_s: float = 0.05,
    ) -> None:
        self.name = name
        self.endpoint = endpoint
        self.unit_id = unit_id
        self.timeout_s = float(timeout_s)
        self.map = register_map or RegisterMap()
        self.settle_tolerance = float(settle_tolerance)
        self.poll_interval_s = float(poll_interval_s)
        self._client = client
        self._connected = False
        self._lock = threading.RLock()
        self._write_line = self._transcript_writer(transcript)

    @classmethod
    def tcp(
        cls, host: str = "127.0.0.1", port: int = 502, timeout_s: float = 1.0, **options: Any
    ) -> ModbusCollimator:
        """Collimator on Modbus TCP at `host`:`port`; `options` (unit_id, register_map, name,
        transcript, settle_tolerance, poll_interval_s) go to the constructor."""
        client = ModbusTcpClient(host, port=port, timeout=timeout_s, retries=0)
        return cls(client, f"{host}:{port}", timeout_s=timeout_s, **options)

    @classmethod
    def rtu(
        cls,
        port: str = "/dev/ttyUSB0",
        baudrate: int = 19200,
        timeout_s: float = 1.0,
        parity: str = "N",
        stopbits: int = 1,
        **options: Any,
    ) -> ModbusCollimator:
        """Collimator on Modbus RTU on serial `port` (8 data bits); `options` as for `tcp`."""
        client = ModbusSerialClient(
            port, baudrate=baudrate, parity=parity, stopbits=stopbits, timeout=timeout_s, retries=0
        )
        return cls(client, port, timeout_s=timeout_s, **options)

    # ---------------------------------------------------------------- lifecycle
    def connect(self) -> None:
        """Open the link; `DeviceError` naming the endpoint if it cannot."""
        with self._lock:
            if not self._client.connect():
                raise DeviceError(
                    DEVICE,
                    f"cannot connect to Modbus {self._kind()} {self.endpoint}: check that the "
                    "light source is powered and cabled, and the host/port (or serial port) in "
                    "the config",
                )
            self._connected = True

    def close(self) -> None:
        """Close the link."""
        with self._lock:
            self._client.close()
            self._connected = False

    # ---------------------------------------------------------------- Collimator API
    def identify(self) -> str:
        """``"<vendor> <model> serial <serial> firmware <fw>"`` from the identity registers."""
        m = self.map
        if m.identity_length_regs == 0:
            return f"Modbus collimator at {self.endpoint} unit {self.unit_id}"
        keys = ("vendor", "model", "serial_number", "firmware")
        regs = self._read_input_spans({k: (getattr(m, k), m.identity_length_regs) for k in keys})
        text = {k: decode_string(regs[k]) for k in keys}
        return (
            f"{text['vendor']} {text['model']} serial {text['serial_number']} "
            f"firmware {text['firmware']}"
        )

    def set_intensity(self, fraction: float) -> None:
        """Set the lamp output set-point, a fraction of full output in [0, 1]."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"intensity must be a fraction in [0, 1], got {fraction}")
        self._write(
            "write_register", self.map.intensity_setpoint, self.map.intensity_to_counts(fraction)
        )

    def setpoint(self) -> float:
        """The intensity set-point held by the device (fraction of full output)."""
        counts = self._read("read_holding_registers", self.map.intensity_setpoint, 1)[0]
        return self._checked_intensity(counts, "intensity set-point")

    def intensity(self) -> float:
        """The intensity read back from the lamp (fraction of full output)."""
        counts = self._read("read_input_registers", self.map.intensity_readback, 1)[0]
        return self._checked_intensity(counts, "intensity read-back")

    def open_shutter(self) -> None:
        """Open the shutter; `DeviceFault` (shutter left closed) on a lamp or temperature fault."""
        self._raise_on_fault(self.status())
        self._write("write_register", self.map.shutter_command, self.map.shutter_open_value)

    def close_shutter(self) -> None:
        self._write("write_register", self.map.shutter_command, self.map.shutter_closed_value)

    def set_lamp(self, on: bool) -> None:
        """Switch the lamp on (starts its warm-up) or off."""
        value = self.map.lamp_on_value if on else self.map.lamp_off_value
        self._write("write_register", self.map.lamp_command, value)

    def reset_faults(self) -> None:
        """Acknowledge latched faults (write the fault-reset command)."""
        self._write("write_register", self.map.fault_reset, self.map.fault_reset_value)

    def status(self) -> CollimatorStatus:
        """Read status word, intensity, temperature and lamp hours (range-checked)."""
        return self._status_and_flags()[0]

    def wait_ready(self, timeout_s: float) -> None:
        """Block until the lamp is warm, ready and within `settle_tolerance` of its set-point.

        Switches the lamp on if it is off. `DeviceFault` on a lamp fault or over-temperature
        (shutter closed first), `DeviceTimeout` if not ready after `timeout_s` seconds.
        """
        deadline = time.monotonic() + timeout_s
        target = self.setpoint()
        status, flags = self._status_and_flags()
        if not flags["lamp_on"] and not (status.lamp_fault or status.over_temperature):
            self.set_lamp(True)
        while True:
            self._raise_on_fault(status)
            if status.ready and abs(status.intensity - target) <= self.settle_tolerance:
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                state = "warming up" if status.warming_up else "not ready"
                raise DeviceTimeout(
                    DEVICE,
                    f"lamp {state} after {timeout_s:g} s (intensity {status.intensity:.4f}, "
                    f"set-point {target:.4f}): allow a longer warm-up timeout or check the lamp",
                )
            time.sleep(min(self.poll_interval_s, remaining))
            status, flags = self._status_and_flags()

    def safe_state(self) -> None:
        """Close the shutter; never raises (a dead link is logged)."""
        try:
            if not self._connected:
                self.connect()
            self.close_shutter()
        except (StationError, OSError) as exc:
            log.warning("collimator safe state: could not close the shutter: %s", exc)

    # ---------------------------------------------------------------- helpers
    def _kind(self) -> str:
        return "TCP" if isinstance(self._client, ModbusTcpClient) else "RTU"

    def _status_and_flags(self) -> tuple[CollimatorStatus, dict[str, bool]]:
        m = self.map
        spans = {
            "status_word": (m.status_word, 1),
            "intensity_readback": (m.intensity_readback, 1),
            "temperature": (m.temperature, 1),
            "lamp_hours": (m.lamp_hours, 2),
        }
        regs = self._read_input_spans(spans)
        flags = m.decode_status(regs["status_word"][0])
        temperature_c = m.counts_to_temperature_c(regs["temperature"][0])
        lo, hi = TEMPERATURE_RANGE_C
        if not lo <= temperature_c <= hi:
            raise ProtocolError(
                DEVICE,
                f"temperature read-back {temperature_c:g} degC is outside {lo:g}..{hi:g} degC: "
                "check the temperature address and temperature_scale_c in the register map",
            )
        status = CollimatorStatus(
            ready=flags["ready"],
            warming_up=flags["warming_up"],
            lamp_fault=flags["lamp_fault"],
            over_temperature=flags["over_temperature"],
            shutter_open=flags["shutter_open"],
            intensity=self._checked_intensity(regs["intensity_readback"][0], "intensity read-back"),
            temperature_c=temperature_c,
            lamp_hours=m.regs_to_lamp_hours(regs["lamp_hours"]),
        )
        return status, flags

    def _raise_on_fault(self, status: CollimatorStatus) -> None:
        if not (status.lamp_fault or status.over_temperature):
            return
        self.safe_state()
        if status.lamp_fault:
            raise DeviceFault(
                DEVICE,
                1 << self.map.bit_lamp_fault,
                "lamp fault reported in the status word",
                "Shutter closed. Check or replace the lamp, then call reset_faults() and "
                "wait_ready() again",
            )
        raise DeviceFault(
            DEVICE,
            1 << self.map.bit_over_temperature,
            f"over-temperature reported in the status word ({status.temperature_c:.1f} degC)",
            "Shutter closed. Check the fan and ventilation, let the source cool, then call "
            "reset_faults() and wait_ready() again",
        )

    def _checked_intensity(self, counts: int, what: str) -> float:
        fraction = self.map.counts_to_intensity(counts)
        if fraction > 1.0 + 1e-9:
            raise ProtocolError(
                DEVICE,
                f"{what} {100 * fraction:.2f} % exceeds 100 %: check the address and "
                "intensity_scale in the register map",
            )
        return fraction

    def _read_input_spans(self, spans: dict[str, tuple[int, int]]) -> dict[str, list[int]]:
        """Read input-register quantities, one request per run of adjacent addresses."""
        ordered = sorted(spans.items(), key=lambda kv: kv[1][0])
        groups: list[list[tuple[str, int, int]]] = []
        for key, (address, count) in ordered:
            if groups:
                first, last = groups[-1][0], groups[-1][-1]
                if address == last[1] + last[2] and address + count - first[1] <= MAX_READ_REGS:
                    groups[-1].append((key, address, count))
                    continue
            groups.append([(key, address, count)])
        out: dict[str, list[int]] = {}
        for group in groups:
            start = group[0][1]
            total = group[-1][1] + group[-1][2] - start
            regs = self._read("read_input_registers", start, total)
            for key, address, count in group:
                out[key] = regs[address - start : address - start + count]
        return out

    def _read(self, function: str, address: int, count: int) -> list[int]:
        reply = self._transact(function, address, f"count={count}", count=count)
        regs = list(reply.registers)
        if len(regs) != count:
            raise ProtocolError(
                DEVICE,
                f"{function} at {address} asked {count} registers, got {len(regs)}: "
                "check the register map and the device firmware",
            )
        return regs

    def _write(self, function: str, address: int, value: int) -> None:
        self._transact(function, address, f"values=[{value}]", value=value)

    def _transact(self, function: str, address: int, request: str, **kwargs: int) -> Any:
        """One Modbus request -> reply, every failure mapped to a typed error."""
        with self._lock:
            if not self._connected:
                raise DeviceNotConnected(
                    DEVICE, f"no open link to {self.endpoint}: call connect() first"
                )
            head = f"{function} unit={self.unit_id} addr={address} {request}"
            try:
                reply = getattr(self._client, function)(address, device_id=self.unit_id, **kwargs)
            except ModbusIOException as exc:
                self._note(head, "timeout")
                raise DeviceTimeout(
                    DEVICE,
                    f"no reply from {self.endpoint} unit {self.unit_id} within "
                    f"{self.timeout_s:g} s ({function} at {address}): check power, cable, "
                    "unit id and baud rate",
                ) from exc
            except ConnectionException as exc:
                self._note(head, "connection lost")
                raise DeviceError(
                    DEVICE,
                    f"lost the Modbus {self._kind()} connection to {self.endpoint}: check the "
                    "cable and that the light source is powered, then connect() again",
                ) from exc
            except ModbusException as exc:
                self._note(head, f"protocol error {exc}")
                raise ProtocolError(DEVICE, f"{function} at {address}: {exc}") from exc
            if isinstance(reply, ExceptionResponse) or reply.isError():
                code = int(getattr(reply, "exception_code", 0))
                meaning, hint = MODBUS_EXCEPTIONS.get(
                    code, ("unknown Modbus exception", "see the device manual")
                )
                self._note(head, f"exception {code} ({meaning})")
                raise DeviceFault(
                    DEVICE,
                    code,
                    f"Modbus exception {code} ({meaning}) on {function} at address {address}",
                    hint,
                )
            self._note(head, str(list(reply.registers)) if "count" in kwargs else "ok")
            return reply

    def _note(self, head: str, outcome: str) -> None:
        if self._write_line is not None:
            stamp = datetime.now(UTC).isoformat(timespec="microseconds")
            self._write_line(f"{stamp} {head} -> {outcome}")

    def _transcript_writer(self, transcript: Transcript | None) -> Callable[[str], None] | None:
        if transcript is None:
            return None
        if isinstance(transcript, str | os.PathLike):
            path = os.fspath(transcript)

            def append_line(line: str) -> None:
                with open(path, "a", encoding="utf-8") as stream:
                    stream.write(line + "\n")

            return append_line
        if hasattr(transcript, "write"):
            stream = transcript

            def write_line(line: str) -> None:
                stream.write(line + "\n")
                stream.flush()

            return write_line
        if callable(transcript):
            return transcript
        raise TypeError(f"transcript must be a callable, a text file or a path, got {transcript!r}")
