"""PI GCS 2.0 command interpreter of the simulated hexapod controller (docs/devices-stage.md).

`GcsInterpreter.feed(rx, data)` takes the bytes one connection sent (LF-ended command lines
and the single-byte commands 0x05, 0x07, 0x18), runs each command on a `StageMotion` and
returns the reply bytes: lines joined by " \\n", ended by "\\n"; set commands answer nothing
and record an error code that ERR? reports and clears. Reply faults (no reply, garbled,
truncated) and a refused next set command are injected here. No I/O: a server moves the bytes.
Thread-safe: `lock` is held while a command runs; hold it to read the motion model elsewhere.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from sim_backend.stage_motion import AXES, StageMotion

# PI GCS 2.0 controller error codes the emulator raises (see drivers/gcs_protocol.py).
E_PARAM_SYNTAX = 1
E_UNKNOWN_COMMAND = 2
E_MOVE_WITHOUT_REF_OR_NO_SERVO = 5
E_POS_OUT_OF_LIMITS = 7
E_VEL_OUT_OF_LIMITS = 8
E_STOP = 10
E_INVALID_AXIS = 15
E_PARAM_NR = 24

REPLY_FAULTS = ("no_reply", "garbled", "truncated", "error_code")
_SINGLE_BYTE = (0x05, 0x07, 0x18)
_READY, _BUSY = 0xB1, 0xB0


def _fmt(value: float) -> str:
    return f"{value:.7f}"


class GcsInterpreter:
    """GCS 2.0 commands -> replies and motion, with the controller's error register."""

    def __init__(self, motion: StageMotion, idn: str) -> None:
        self.motion = motion
        self.idn = idn  # the *IDN? answer
        self.lock = threading.RLock()
        self.error = 0
        self.command_count = 0  # commands received (lines and single bytes, every channel)
        self.halt_count = 0  # HLT, STP and 0x18 commands executed
        self._no_reply = False
        self._garble_n = 0
        self._truncate_n = 0
        self._inject_code: int | None = None

    # ---------------------------------------------------------------- faults

    def inject(self, fault: str, n: int = 1, code: int = E_PARAM_SYNTAX) -> None:
        """One of `REPLY_FAULTS`: `n` replies garbled/truncated, `code` for error_code."""
        with self.lock:
            if fault == "no_reply":
                self._no_reply = True
            elif fault == "garbled":
                self._garble_n += int(n)
            elif fault == "truncated":
                self._truncate_n += int(n)
            elif fault == "error_code":
                self._inject_code = int(code)
            else:
                raise ValueError(f"unknown reply fault {fault!r}; use one of {REPLY_FAULTS}")

    def clear_faults(self) -> None:
        with self.lock:
            self._no_reply = False
            self._garble_n = self._truncate_n = 0
            self._inject_code = None

    # ---------------------------------------------------------------- bytes

    def feed(self, rx: bytearray, data: bytes) -> bytes:
        """Consume bytes from one connection (`rx`: its partial line); return the reply bytes."""
        out = bytearray()
        for byte in data:
            if byte in _SINGLE_BYTE:
                with self.lock:
                    self.command_count += 1
                    reply = self.single_byte(byte)
                    if reply is not None:
                        out += self._emit(reply)
            elif byte == 0x0A:
                line = rx.decode("ascii", errors="replace").strip()
                rx.clear()
                if not line:
                    continue
                with self.lock:
                    self.command_count += 1
                    lines = self.execute(line)
                    if lines is not None:
                        out += self._emit((" \n".join(lines) + "\n").encode("ascii"))
            else:
                rx.append(byte)
        return bytes(out)

    def _emit(self, reply: bytes) -> bytes:
        if self._no_reply:
            return b""
        if self._garble_n:
            self._garble_n -= 1
            return bytes(b ^ 0x80 for b in reply[:-1]) + b"\n"
        if self._truncate_n:
            self._truncate_n -= 1
            return reply[: max(1, len(reply) // 2)]
        return reply

    # ---------------------------------------------------------------- commands

    def single_byte(self, code: int) -> bytes | None:
        """#5 (moving mask), #7 (ready/busy) or #24 (stop all); the reply, None for #24."""
        motion = self.motion
        t = motion.now()
        if code == 0x05:
            mask = sum(1 << i for i, moving in enumerate(motion.moving_mask(t)) if moving)
            return f"{mask:X}\n".encode()
        if code == 0x07:
            return bytes([_BUSY if motion.referencing else _READY]) + b"\n"
        self._halt(t)
        return None

    def execute(self, line: str) -> list[str] | None:
        """Run one command line; the reply lines for a query, None for a set command."""
        tokens = line.split()
        if not tokens:
            return None
        name, args = tokens[0], tokens[1:]
        motion = self.motion
        t = motion.now()
        if not name.endswith("?") and name not in ("HLT", "STP") and self._inject_code is not None:
            self.error = self._inject_code
            self._inject_code = None
            return None
        if name == "*IDN?":
            return [self.idn]
        if name == "ERR?":
            code, self.error = self.error, 0
            return [str(code)]
        if name in ("POS?", "ONT?", "SVO?", "FRF?", "NLM?", "PLM?"):
            axes = self._axis_list(args)
            if axes is None:
                return None
            if name == "POS?":
                texts = [_fmt(v) for v in motion.pose_at(t)[0]]
            elif name == "ONT?":
                texts = ["1" if f else "0" for f in motion.on_target(t)]
            elif name == "SVO?":
                texts = ["1" if f else "0" for f in motion.servo]
            elif name == "FRF?":
                texts = ["1" if motion.referenced else "0"] * 6
            else:
                limits = motion.lower_limits if name == "NLM?" else motion.upper_limits
                texts = [_fmt(v) for v in limits]
            return [f"{AXES[i]}={texts[i]}" for i in axes]
        if name == "SAI?":
            return list(AXES)
        if name == "VEL?":
            return [_fmt(motion.velocity_mm_s)]
        if name == "VMO?":
            values = self._pairs(args)
            if values is None:
                return None
            return ["1" if motion.inside_limits(self._target(values, relative=False)) else "0"]
        if name in ("MOV", "MVR"):
            self._move(t, args, relative=name == "MVR")
        elif name == "SVO":
            values = self._pairs(args, flag=True)
            if values is not None:
                motion.set_servo(t, {index: value == 1.0 for index, value in values.items()})
        elif name == "FRF":
            if self._axis_list(args) is None:
                return None
            if not motion.servo.all():
                self.error = E_MOVE_WITHOUT_REF_OR_NO_SERVO
                return None
            motion.reference(t)
        elif name == "VEL":
            self._velocity(args)
        elif name in ("HLT", "STP"):
            if self._axis_list(args) is not None:
                self._halt(t)
        else:
            self.error = E_UNKNOWN_COMMAND
        return None

    def _halt(self, t: float) -> None:
        self.motion.halt(t)
        self.halt_count += 1
        self.error = E_STOP

    def _move(self, t: float, args: list[str], relative: bool) -> None:
        values = self._pairs(args)
        if values is None:
            return
        if not self.motion.ready_to_move():
            self.error = E_MOVE_WITHOUT_REF_OR_NO_SERVO
            return
        target = self._target(values, relative)
        if not self.motion.inside_limits(target):
            self.error = E_POS_OUT_OF_LIMITS
            return
        self.motion.move_to(t, target)

    def _target(self, values: dict[int, float], relative: bool) -> np.ndarray:
        """The commanded pose with `values` set (or added, `relative`) on their axes."""
        target = self.motion.target()
        for index, value in values.items():
            target[index] = target[index] + value if relative else value
        return target

    def _velocity(self, args: list[str]) -> None:
        if len(args) != 1:
            self.error = E_PARAM_NR
            return
        try:
            velocity = float(args[0])
        except ValueError:
            self.error = E_PARAM_SYNTAX
            return
        if not self.motion.velocity_allowed(velocity):
            self.error = E_VEL_OUT_OF_LIMITS
            return
        self.motion.set_velocity(velocity)

    # ---------------------------------------------------------------- arguments

    def _axis_list(self, args: list[str]) -> list[int] | None:
        if not args:
            return list(range(6))
        if any(a not in AXES for a in args):
            self.error = E_INVALID_AXIS
            return None
        return [AXES.index(a) for a in args]

    def _pairs(self, args: list[str], flag: bool = False) -> dict[int, float] | None:
        """Axis/value pairs as {axis index: value}; None (error set) if malformed."""
        if not args or len(args) % 2:
            self.error = E_PARAM_SYNTAX
            return None
        values: dict[int, float] = {}
        for axis, text in zip(args[::2], args[1::2]):
            if axis not in AXES:
                self.error = E_INVALID_AXIS
                return None
            if flag and text not in ("0", "1"):
                self.error = E_PARAM_SYNTAX
                return None
            try:
                value = float(text)
            except ValueError:
                self.error = E_PARAM_SYNTAX
                return None
            if not math.isfinite(value):
                self.error = E_PARAM_SYNTAX
                return None
            values[AXES.index(axis)] = value
        return values
