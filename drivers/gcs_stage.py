"""Six-axis stage (PI hexapod controller, e.g. C-887) over GCS 2.0 on serial or TCP.

`GcsStage` implements `station.devices.Stage` in *stage* coordinates only (X, Y, Z in
mm, U, V, W in degrees); mapping stage axes to detector axes is the bench's job.

Transport: ``serial.serial_for_url(url, ...)``, so `url` is a serial device
(``/dev/ttyUSB0``, a pty path) or ``socket://HOST:PORT`` (GCS over TCP, port 50000 on
PI controllers). `timeout_s` is the total wait for one reply. No reply gives
`DeviceTimeout`; a garbled, truncated or unexpected reply gives `ProtocolError`; a lost
link gives `DeviceError` and closes the port. After a timeout or a bad reply the input
is drained (resynchronised) so the next answer is not the late answer of an old question.

Every set command is followed by ``ERR?``; a non-zero code raises
`DeviceFault(code, meaning, hint)` with PI's meaning (see `drivers.gcs_protocol`).

Transcript: pass a callable taking one line, or a text file; every byte sent and
received is logged as ``<unix time> >> <bytes>`` / ``<unix time> << <bytes>`` (escaped,
see `gcs_protocol.escape_bytes`). One lock serialises each command and its reply, so a
`GcsStage` may be shared between threads.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import serial

from drivers import gcs_protocol as gcs
from station.devices import STAGE_AXES, DeviceLink
from station.errors import (
    DeviceError,
    DeviceFault,
    DeviceNotConnected,
    DeviceTimeout,
    ProtocolError,
)

log = logging.getLogger(__name__)

READ_POLL_S = 0.02  # granularity of the reply deadline
RESYNC_QUIET_S = 0.02  # silence that ends a resynchronisation
RESYNC_MAX_S = 0.1  # longest resynchronisation
MAX_STALE_BYTES = 65536
REFERENCING_FAILED = 45


def _disable_nagle(port: Any) -> None:
    """For ``socket://`` ports: send each small command at once (a set command and its ERR?
    would otherwise wait for a delayed ACK, ~40 ms). pyserial keeps the socket in ``_socket``."""
    sock = getattr(port, "_socket", None)
    if isinstance(sock, socket.socket):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class GcsStage(DeviceLink):
    """A PI GCS 2.0 hexapod stage (see module docstring)."""

    def __init__(
        self,
        url: str,
        baudrate: int = 115200,
        timeout_s: float = 2.0,
        axes: tuple[str, ...] = STAGE_AXES,
        name: str = "stage",
        transcript: Callable[[str], Any] | Any | None = None,
        *,
        poll_s: float = 0.01,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        unknown = [a for a in axes if a not in STAGE_AXES]
        if unknown or not axes:
            raise ValueError(f"axes must be a non-empty subset of {STAGE_AXES}, got {axes}")
        self.url = url
        self.baudrate = int(baudrate)
        self.timeout_s = float(timeout_s)
        self.axes = tuple(axes)
        self.name = name
        self.poll_s = float(poll_s)
        self._transcript = transcript
        self._port: Any | None = None
        self._lock = threading.RLock()

    # ================================================================= connection

    def connect(self) -> None:
        """Open the port and check the link with ``ERR?`` (clearing any stale error)."""
        with self._lock:
            if self._port is not None:
                return
            try:
                self._port = serial.serial_for_url(
                    self.url,
                    baudrate=self.baudrate,
                    timeout=min(READ_POLL_S, self.timeout_s),
                    write_timeout=self.timeout_s,
                )
            except (serial.SerialException, OSError, ValueError) as error:
                raise DeviceError(
                    self.name,
                    f"cannot open {self.url!r}: {error}. Check the port path (or host:port), "
                    "that the controller is powered and that no other program holds the port",
                ) from error
            _disable_nagle(self._port)
            try:
                self.last_error()
            except DeviceError:
                self._close_port()
                raise

    def close(self) -> None:
        """Close the port (idempotent); motion is not stopped (use `safe_state`)."""
        with self._lock:
            self._close_port()

    @property
    def connected(self) -> bool:
        return self._port is not None

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError) as error:
                log.debug("%s: closing %s: %s", self.name, self.url, error)

    # ================================================================= transport

    def _log(self, direction: str, data: bytes | bytearray) -> None:
        if self._transcript is None or not data:
            return
        line = f"{time.time():.6f} {direction} {gcs.escape_bytes(bytes(data))}"
        if callable(self._transcript):
            self._transcript(line)
        else:
            self._transcript.write(line + "\n")

    def _require_port(self) -> Any:
        if self._port is None:
            raise DeviceNotConnected(
                self.name, f"not connected to {self.url!r}; call connect() first (or reconnect)"
            )
        return self._port

    def _transact(self, payload: bytes, label: str, reply: bool) -> bytes | None:
        """Send `payload`; with `reply`, return one complete reply (raw bytes)."""
        port = self._require_port()
        try:
            self._drain_stale(port)
            self._log(">>", payload)
            port.write(payload)
            return self._read_reply(port, label) if reply else None
        except serial.SerialTimeoutException as error:
            self._close_port()
            raise DeviceTimeout(
                self.name,
                f"could not send {label!r} within {self.timeout_s:.2f} s: {error}. "
                "Check the cable and the flow control settings, then reconnect",
            ) from error
        except (serial.SerialException, OSError) as error:
            self._close_port()
            raise DeviceError(
                self.name,
                f"connection to {self.url!r} lost during {label!r}: {error}. Check the cable "
                "(or network) and the controller power, then reconnect",
            ) from error

    def _drain_stale(self, port: Any) -> None:
        stale = bytearray()
        while len(stale) < MAX_STALE_BYTES:
            waiting = port.in_waiting
            if not waiting:
                break
            stale += port.read(waiting)
        self._log("<< (stale)", stale)

    def _read_reply(self, port: Any, label: str) -> bytes:
        deadline = time.monotonic() + self.timeout_s
        buffer = bytearray()
        while True:
            end = gcs.reply_end(buffer)
            if end is not None:
                self._log("<<", buffer)
                if end < len(buffer):
                    self._resync(port)
                    raise self._protocol_error(label, "extra bytes after the reply", buffer)
                return bytes(buffer)
            if time.monotonic() >= deadline:
                break
            buffer += port.read(max(1, port.in_waiting))
        self._log("<<", buffer)
        self._resync(port)
        if buffer:
            raise self._protocol_error(label, "truncated reply (no final LF in time)", buffer)
        raise DeviceTimeout(
            self.name,
            f"no reply to {label!r} within {self.timeout_s:.2f} s from {self.url!r}. Check the "
            f"cable, the controller power, the baud rate ({self.baudrate}) and the port/URL",
        )

    def _resync(self, port: Any) -> None:
        """Drain input until it stays quiet, so a late reply cannot answer the next question."""
        start = time.monotonic()
        quiet_until = start + RESYNC_QUIET_S
        drained = bytearray()
        while (now := time.monotonic()) < quiet_until and now < start + RESYNC_MAX_S:
            waiting = port.in_waiting
            if waiting:
                drained += port.read(waiting)
                quiet_until = time.monotonic() + RESYNC_QUIET_S
            else:
                time.sleep(0.002)
        self._log("<< (discarded)", drained)

    def _protocol_error(self, label: str, reason: str, raw: bytes | bytearray) -> ProtocolError:
        return ProtocolError(
            self.name,
            f"bad reply to {label!r}: {reason}: {bytes(raw)[:80]!r}. Check the baud rate "
            f"({self.baudrate}), the cable and that no other program uses {self.url!r}; the "
            "input was resynchronised, so the command may be retried",
        )

    # ================================================================= GCS primitives

    def query(self, command: str) -> list[str]:
        """Send a query (e.g. ``"POS? X"``); return its reply lines (continuations removed)."""
        with self._lock:
            raw = self._transact(gcs.encode_command(command), command, reply=True)
            return self._split(command, raw)

    def _split(self, label: str, raw: bytes) -> list[str]:
        try:
            return gcs.split_reply(raw)
        except gcs.ReplyFormatError as error:
            self._resync(self._require_port())
            raise self._protocol_error(label, str(error), raw) from error

    def _query_parsed(self, command: str, parse: Callable[[list[str]], Any]) -> Any:
        with self._lock:
            lines = self.query(command)
            try:
                return parse(lines)
            except gcs.ReplyFormatError as error:
                self._resync(self._require_port())
                reply = (" \n".join(lines) + "\n").encode("ascii", "replace")
                raise self._protocol_error(command, str(error), reply) from error

    def _query_byte(self, code: int, label: str) -> bytes:
        with self._lock:
            return self._transact(bytes([code]), label, reply=True)

    def command(self, command: str, ok_codes: tuple[int, ...] = ()) -> None:
        """Send a set command and ``ERR?``; `DeviceFault` unless the code is 0 or in `ok_codes`."""
        with self._lock:
            self._transact(gcs.encode_command(command), command, reply=False)
            code = self.last_error()
        if code and code not in ok_codes:
            raise DeviceFault(
                self.name,
                code,
                gcs.error_meaning(code),
                f"{gcs.error_hint(code)} (command {command!r})",
            )

    def last_error(self) -> int:
        """``ERR?``: the controller's last error code (0: none); reading clears it."""
        return self._query_parsed("ERR?", lambda lines: gcs.parse_int(gcs.parse_single(lines)))

    # ================================================================= Stage interface

    def identify(self) -> str:
        """``*IDN?``: the controller's identification string."""
        return self._query_parsed("*IDN?", gcs.parse_single)

    def set_servo(self, on: bool) -> None:
        """``SVO``: servo on/off for every axis."""
        self.command(gcs.format_command("SVO", {axis: bool(on) for axis in self.axes}))

    def servo_state(self) -> dict[str, bool]:
        """``SVO?``: servo state per axis."""
        return self._axis_query("SVO?", gcs.parse_flag)

    def reference(self, timeout_s: float = 60.0) -> None:
        """Servo on, ``FRF`` (reference all axes), wait until ``#7`` is ready and ``FRF?`` is 1."""
        deadline = time.monotonic() + timeout_s
        self.set_servo(True)
        self.command("FRF")
        while True:
            if self.is_ready():
                if self.is_referenced():
                    return
                code = self.last_error() or REFERENCING_FAILED
                raise DeviceFault(
                    self.name,
                    code,
                    gcs.error_meaning(code),
                    "Referencing did not complete: clear the cause and reference again",
                )
            if time.monotonic() >= deadline:
                raise DeviceTimeout(
                    self.name,
                    f"referencing not finished after {timeout_s:.1f} s. Check for obstructions "
                    "and the cables, raise the reference timeout if the stage is slow; the stage "
                    "may still be moving: halt it",
                )
            time.sleep(self.poll_s)

    def is_referenced(self) -> bool:
        """``FRF?``: True when every axis is referenced."""
        return all(self._axis_query("FRF?", gcs.parse_flag).values())

    def move_absolute(self, target: Mapping[str, float]) -> None:
        """``MOV``: start a move of the named axes to absolute positions (mm, deg)."""
        values = self._check_pose(target)
        if values:
            self.command(gcs.format_command("MOV", values))

    def move_relative(self, delta: Mapping[str, float]) -> None:
        """``MVR``: start a move by `delta` from the current target (mm, deg)."""
        values = self._check_pose(delta)
        if values:
            self.command(gcs.format_command("MVR", values))

    def can_move(self, target: Mapping[str, float]) -> bool:
        """``VMO?``: True if the controller could move to `target` (workspace check, no motion)."""
        values = self._check_pose(target)
        if not values:
            return True
        command = gcs.format_command("VMO?", values)
        return self._query_parsed(command, lambda lines: gcs.parse_flag(gcs.parse_single(lines)))

    def on_target(self) -> dict[str, bool]:
        """``ONT?``: on-target state per axis."""
        return self._axis_query("ONT?", gcs.parse_flag)

    def wait_on_target(self, timeout_s: float) -> None:
        """Poll ``ONT?`` until every axis is on target; `DeviceTimeout` after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            flags = self.on_target()
            if all(flags.values()):
                return
            now = time.monotonic()
            if now >= deadline:
                late = [axis for axis, ok in flags.items() if not ok]
                raise DeviceTimeout(
                    self.name,
                    f"axes {', '.join(late)} not on target after {timeout_s:.2f} s. Check for an "
                    "obstruction or a blocked axis, the move distance and the velocity (VEL?); "
                    "halt the stage before retrying",
                )
            time.sleep(min(self.poll_s, deadline - now))

    def position(self) -> dict[str, float]:
        """``POS?``: reported position per axis (mm, deg)."""
        return self._axis_query("POS?", gcs.parse_float)

    def velocity(self) -> float:
        """``VEL?``: platform velocity (mm/s; rotations at the controller's matching deg/s)."""
        return self._query_parsed("VEL?", lambda lines: gcs.parse_float(gcs.parse_single(lines)))

    def set_velocity(self, velocity: float) -> None:
        """``VEL``: set the platform velocity (mm/s)."""
        self.command(f"VEL {gcs.format_float(float(velocity))}")

    def soft_limits(self) -> dict[str, tuple[float, float]]:
        """``NLM?``/``PLM?``: (lower, upper) soft limit per axis (mm, deg)."""
        with self._lock:
            low = self._axis_query("NLM?", gcs.parse_float)
            high = self._axis_query("PLM?", gcs.parse_float)
        return {axis: (low[axis], high[axis]) for axis in self.axes}

    def moving_axes(self) -> dict[str, bool]:
        """``#5``: which axes are moving (bit i of the hex mask is axis i of `axes`)."""
        raw = self._query_byte(gcs.MOTION_STATUS, "#5")
        mask = self._parse_raw("#5", raw, lambda r: gcs.parse_hex_mask(gcs.split_reply(r)[0]))
        return {axis: bool(mask >> i & 1) for i, axis in enumerate(self.axes)}

    def is_ready(self) -> bool:
        """``#7``: True when the controller is ready (not busy referencing)."""
        raw = self._query_byte(gcs.CONTROLLER_READY, "#7")
        return self._parse_raw("#7", raw, gcs.parse_ready)

    def halt(self) -> None:
        """``HLT``: stop all axes now; the error 10 it sets is read back and cleared."""
        self.command("HLT", ok_codes=(10,))

    def stop(self) -> None:
        """``STP``: emergency stop of all axes; error 10 is read back and cleared."""
        self.command("STP", ok_codes=(10,))

    def safe_state(self) -> None:
        """Halt the stage; never raises. Reconnects once if the link was lost."""
        for attempt in range(2):
            try:
                if self._port is None:
                    self.connect()
                self.halt()
                return
            except DeviceTimeout as error:
                log.error("%s: safe state: halt not confirmed: %s", self.name, error)
                return
            except DeviceFault as error:
                log.error("%s: safe state: halt answered with %s", self.name, error)
                return
            except DeviceError as error:
                log.error("%s: safe state, attempt %d: %s", self.name, attempt + 1, error)
        log.error("%s: safe state: could not halt the stage; use its stop button", self.name)

    # ================================================================= helpers

    def _check_pose(self, pose: Mapping[str, float]) -> dict[str, float]:
        unknown = [axis for axis in pose if axis not in self.axes]
        if unknown:
            raise ValueError(f"unknown stage axes {unknown}; this stage has {self.axes}")
        return {axis: float(value) for axis, value in pose.items()}

    def _axis_query(self, name: str, convert: Callable[[str], Any]) -> dict[str, Any]:
        command = gcs.format_command(name, self.axes)

        def parse(lines: list[str]) -> dict[str, Any]:
            texts = gcs.parse_axis_values(lines, self.axes)
            return {axis: convert(text) for axis, text in texts.items()}

        return self._query_parsed(command, parse)

    def _parse_raw(self, label: str, raw: bytes, parse: Callable[[bytes], Any]) -> Any:
        try:
            return parse(raw)
        except gcs.ReplyFormatError as error:
            with self._lock:
                self._resync(self._require_port())
            raise self._protocol_error(label, str(error), raw) from error
