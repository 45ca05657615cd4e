"""Emulated six-axis hexapod controller speaking PI GCS 2.0 (a simulated C-887).

The emulator serves the GCS dialect of docs/devices-stage.md on a pseudo-terminal
(`serve_pty`, a raw pty whose stable path a client opens with pyserial) and on a
loopback TCP port (`serve_tcp`), both from one daemon thread. The real driver
(`drivers.gcs_stage.GcsStage`) talks to it exactly as to a controller.

Physics (simulated seconds on `SimClock`):
- A move is a vector move: all axes start together and arrive together after
  ``max(|dXYZ| / v_lin, |dUVW| / v_rot)`` and are on target ``settle_s`` later.
- The controller's *reported* position (POS?) sits on the resolution grid; the *true*
  position (`actual_pose`) adds a random positioning error drawn once per move from
  ``default_rng(SeedSequence([seed, step, move_index]))`` (normal, sigma = accuracy).
- Moves need a referenced stage (FRF) with the servo on and targets inside the soft
  limits, else they fail with the controller's error code and nothing moves.
- HLT and STP stop at once and set error 10; ERR? reports and clears the last error.

Units: X, Y, Z in mm, U, V, W in degrees, velocities in mm/s and deg/s. `VEL v` sets
the platform velocity v (mm/s); rotations keep the constructor's deg/s per mm/s ratio.
Axes missing from `limits` get the default workspace (+-50 mm, +-30 deg).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import socket
import threading
from dataclasses import dataclass

import numpy as np

from sim_backend.clock import SimClock
from sim_backend.pty_link import PtyLink

log = logging.getLogger(__name__)

AXES: tuple[str, ...] = ("X", "Y", "Z", "U", "V", "W")
DEFAULT_LIMIT_MM = 50.0
DEFAULT_LIMIT_DEG = 30.0

# PI GCS 2.0 controller error codes the emulator raises (see drivers/gcs_protocol.py).
E_PARAM_SYNTAX = 1
E_UNKNOWN_COMMAND = 2
E_MOVE_WITHOUT_REF_OR_NO_SERVO = 5
E_POS_OUT_OF_LIMITS = 7
E_VEL_OUT_OF_LIMITS = 8
E_STOP = 10
E_INVALID_AXIS = 15
E_PARAM_NR = 24

FAULTS = ("no_reply", "garbled", "truncated", "error_code", "drop_connection", "stuck_axis")
_SINGLE_BYTE = (0x05, 0x07, 0x18)
_READY, _BUSY = 0xB1, 0xB0


@dataclass(frozen=True)
class _Move:
    """One vector move: reported (`rep`) and true poses, linear in time from t0 to t1."""

    t0: float
    t1: float
    rep0: np.ndarray
    rep1: np.ndarray
    true0: np.ndarray
    true1: np.ndarray

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if t >= self.t1:
            return self.rep1.copy(), self.true1.copy()
        if t <= self.t0:
            return self.rep0.copy(), self.true0.copy()
        s = (t - self.t0) / (self.t1 - self.t0)
        return (
            self.rep0 + (self.rep1 - self.rep0) * s,
            self.true0 + (self.true1 - self.true0) * s,
        )


def _fmt(value: float) -> str:
    return f"{value:.7f}"


class StageEmulator:
    """A simulated GCS 2.0 hexapod controller on a pty and a loopback TCP port."""

    def __init__(
        self,
        clock: SimClock,
        limits: dict[str, tuple[float, float]],
        velocity_mm_s: float = 5.0,
        velocity_deg_s: float = 2.0,
        settle_s: float = 0.05,
        resolution_mm: float = 1e-5,
        resolution_deg: float = 1e-6,
        accuracy_mm: float = 6e-5,
        accuracy_deg: float = 6e-5,
        seed: int = 0,
        idn: str = "(c)2026 Physik Instrumente (PI) GmbH & Co. KG, C-887 (simulated), 0, 1.0",
        reference_s: float = 1.0,
        max_velocity_mm_s: float = 25.0,
    ) -> None:
        unknown = set(limits) - set(AXES)
        if unknown:
            raise ValueError(f"unknown stage axes in limits: {sorted(unknown)}; use {AXES}")
        if velocity_mm_s <= 0 or velocity_deg_s <= 0 or velocity_mm_s > max_velocity_mm_s:
            raise ValueError("velocities must be > 0 and velocity_mm_s <= max_velocity_mm_s")
        if resolution_mm <= 0 or resolution_deg <= 0 or accuracy_mm < 0 or accuracy_deg < 0:
            raise ValueError("resolutions must be > 0 and accuracies >= 0")
        lo, hi = [], []
        for axis in AXES:
            default = DEFAULT_LIMIT_MM if axis in AXES[:3] else DEFAULT_LIMIT_DEG
            low, high = limits.get(axis, (-default, default))
            if not float(low) < float(high):
                raise ValueError(f"limits of {axis}: lower {low} must be below upper {high}")
            lo.append(float(low))
            hi.append(float(high))
        self.clock = clock
        self._lo, self._hi = np.array(lo), np.array(hi)
        self._res = np.array([resolution_mm] * 3 + [resolution_deg] * 3)
        self._acc = np.array([accuracy_mm] * 3 + [accuracy_deg] * 3)
        self._rot_per_lin = velocity_deg_s / velocity_mm_s
        self._v_lin = float(velocity_mm_s)
        self._max_v_lin = float(max_velocity_mm_s)
        self.settle_s = float(settle_s)
        self.reference_s = float(reference_s)
        self.seed = int(seed)
        self.idn = idn

        self._lock = threading.RLock()
        self._servo = np.zeros(6, dtype=bool)
        self._referenced = False
        self._ref_done_at: float | None = None
        zero = np.zeros(6)
        t = clock.now()
        self._move = _Move(t, t, zero, zero, zero, zero)
        self._stuck: dict[int, tuple[float, float]] = {}
        self._error = 0
        self._step = 0
        self._move_index = 0
        self.command_count = 0
        self.halt_count = 0
        # faults
        self._no_reply = False
        self._garble_n = 0
        self._truncate_n = 0
        self._inject_code: int | None = None
        # I/O, owned by the server thread once started
        self._pty: PtyLink | None = None
        self._pty_rx = bytearray()
        self._listener: socket.socket | None = None
        self._clients: dict[socket.socket, bytearray] = {}
        self._wake_r = self._wake_w = -1
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._drop_pending: set[str] = set()
        self._drop_done = threading.Event()

    # ================================================================= lifecycle

    def start(self) -> None:
        """Start the server thread (idempotent)."""
        if self._thread is not None:
            return
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="gcs-stage-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread, close every client, socket, pty and pipe fd. Idempotent."""
        if self._thread is not None:
            self._stop.set()
            self._wake()
            self._thread.join(timeout=5.0)
            self._thread = None
        for conn in list(self._clients):
            conn.close()
        self._clients.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._pty is not None:
            self._pty.close()
            self._pty = None
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> StageEmulator:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def serve_pty(self) -> str:
        """Serve on a raw pseudo-terminal; returns the path a client opens (kept over hang-ups)."""
        if self._pty is None:
            self._pty = PtyLink(name="ttyGCS")
            self._pty_rx.clear()
        self.start()
        self._wake()
        return self._pty.path

    def serve_tcp(self, port: int = 0) -> int:
        """Serve GCS over TCP on 127.0.0.1:`port` (0: any free port); returns the real port."""
        if self._listener is None:
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind(("127.0.0.1", port))
            listener.listen(4)
            self._listener = listener
        self.start()
        self._wake()
        return int(self._listener.getsockname()[1])

    # ================================================================= bench queries

    def set_step(self, step: int) -> None:
        """Key the random positioning errors to procedure step `step`; restarts move_index."""
        with self._lock:
            self._step = int(step)
            self._move_index = 0

    def actual_pose(self, t_sim: float | None = None) -> dict[str, float]:
        """True pose (mm, deg) at simulated time `t_sim` (default now), including the error."""
        with self._lock:
            _, true = self._pose_at(self._now(t_sim))
            return dict(zip(AXES, map(float, true)))

    def reported_pose(self, t_sim: float | None = None) -> dict[str, float]:
        """The pose the controller reports (POS?): on the resolution grid, without the error."""
        with self._lock:
            rep, _ = self._pose_at(self._now(t_sim))
            return dict(zip(AXES, map(float, rep)))

    def commanded_pose(self) -> dict[str, float]:
        """Current target pose (mm, deg) on the resolution grid."""
        with self._lock:
            return dict(zip(AXES, map(float, self._move.rep1)))

    def is_moving(self, t_sim: float | None = None) -> bool:
        """True while any axis moves or referencing runs."""
        with self._lock:
            t = self._now(t_sim)
            return bool(self._moving_mask(t).any()) or self._ref_done_at is not None

    @property
    def last_error(self) -> int:
        """The pending GCS error code (peek; ERR? would clear it)."""
        with self._lock:
            return self._error

    # ================================================================= faults

    def inject(self, fault: str, **kw: object) -> None:
        """Inject a fault (see `FAULTS` and docs/devices-stage.md).

        no_reply: execute commands but answer nothing, until `clear_faults`.
        garbled / truncated (n=1): corrupt / cut short the next n replies.
        error_code (code=1): the next set command is refused with that error code.
        drop_connection (channel="all"|"pty"|"tcp"): close TCP clients / hang up the pty.
        stuck_axis (axis="X"): the axis freezes where it is and never reaches its target.
        """
        with self._lock:
            if fault == "no_reply":
                self._no_reply = True
            elif fault == "garbled":
                self._garble_n += int(kw.get("n", 1))
            elif fault == "truncated":
                self._truncate_n += int(kw.get("n", 1))
            elif fault == "error_code":
                self._inject_code = int(kw.get("code", E_PARAM_SYNTAX))
            elif fault == "stuck_axis":
                index = AXES.index(str(kw.get("axis", "X")))
                rep, true = self._pose_at(self.clock.now())
                self._stuck[index] = (float(rep[index]), float(true[index]))
            elif fault != "drop_connection":
                raise ValueError(f"unknown fault {fault!r}; use one of {FAULTS}")
        if fault == "drop_connection":
            channel = str(kw.get("channel", "all"))
            channels = {"pty", "tcp"} if channel == "all" else {channel}
            if self._thread is None:
                self._drop(channels)
                return
            self._drop_done.clear()
            self._drop_pending = channels
            self._wake()
            if not self._drop_done.wait(timeout=5.0):
                raise RuntimeError("the emulator thread did not drop the connection")

    def clear_faults(self) -> None:
        """End every injected fault; a stuck axis resumes its move."""
        with self._lock:
            self._no_reply = False
            self._garble_n = self._truncate_n = 0
            self._inject_code = None
            if self._stuck:
                t = self.clock.now()
                rep, true = self._pose_at(t)
                self._stuck.clear()
                target = self._move
                self._move = _Move(
                    t, t + self._duration(target.rep1 - rep), rep, target.rep1, true, target.true1
                )

    # ================================================================= motion model

    def _now(self, t_sim: float | None) -> float:
        t = self.clock.now() if t_sim is None else float(t_sim)
        if self._ref_done_at is not None and t >= self._ref_done_at:
            self._referenced = True
            self._ref_done_at = None
        return t

    def _pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        rep, true = self._move.at(t)
        rep = np.round(rep / self._res) * self._res
        for index, (frozen_rep, frozen_true) in self._stuck.items():
            rep[index], true[index] = frozen_rep, frozen_true
        return rep, true

    def _moving_mask(self, t: float) -> np.ndarray:
        move = self._move
        mask = (move.rep1 != move.rep0) & (t < move.t1)
        for index, (frozen_rep, _) in self._stuck.items():
            mask[index] = move.rep1[index] != frozen_rep
        return mask

    def _on_target(self, t: float) -> np.ndarray:
        settled = t >= self._move.t1 + self.settle_s
        flags = np.full(6, settled)
        for index, (frozen_rep, _) in self._stuck.items():
            flags[index] = settled and self._move.rep1[index] == frozen_rep
        return flags

    def _duration(self, delta: np.ndarray) -> float:
        v_rot = self._v_lin * self._rot_per_lin
        return max(
            float(np.linalg.norm(delta[:3])) / self._v_lin, float(np.linalg.norm(delta[3:])) / v_rot
        )

    def _start_move(self, t: float, target: np.ndarray, extra_s: float = 0.0) -> None:
        rep0, true0 = self._pose_at(t)
        rep1 = np.round(target / self._res) * self._res
        seq = np.random.SeedSequence([self.seed, self._step, self._move_index])
        self._move_index += 1
        true1 = rep1 + np.random.default_rng(seq).normal(0.0, 1.0, 6) * self._acc
        self._move = _Move(t, t + self._duration(rep1 - rep0) + extra_s, rep0, rep1, true0, true1)

    def _halt(self, t: float) -> None:
        rep, true = self._pose_at(t)
        self._move = _Move(t, t, rep, rep.copy(), true, true.copy())
        if self._ref_done_at is not None:
            self._ref_done_at = None
            self._referenced = False

    # ================================================================= GCS commands

    def _set_error(self, code: int) -> None:
        self._error = code

    def _axis_list(self, args: list[str]) -> list[int] | None:
        if not args:
            return list(range(6))
        if any(a not in AXES for a in args):
            self._set_error(E_INVALID_AXIS)
            return None
        return [AXES.index(a) for a in args]

    def _pairs(self, args: list[str], flag: bool = False) -> dict[int, float] | None:
        if not args or len(args) % 2:
            self._set_error(E_PARAM_SYNTAX)
            return None
        values: dict[int, float] = {}
        for axis, text in zip(args[::2], args[1::2]):
            if axis not in AXES:
                self._set_error(E_INVALID_AXIS)
                return None
            if flag and text not in ("0", "1"):
                self._set_error(E_PARAM_SYNTAX)
                return None
            try:
                value = float(text)
            except ValueError:
                self._set_error(E_PARAM_SYNTAX)
                return None
            if not math.isfinite(value):
                self._set_error(E_PARAM_SYNTAX)
                return None
            values[AXES.index(axis)] = value
        return values

    def _axis_reply(self, axes: list[int], texts: list[str]) -> list[str]:
        return [f"{AXES[i]}={texts[i]}" for i in axes]

    def _execute(self, line: str) -> list[str] | None:
        """Run one command line; the reply lines for a query, None for a set command."""
        tokens = line.split()
        if not tokens:
            return None
        name, args = tokens[0], tokens[1:]
        t = self._now(None)
        if not name.endswith("?") and name not in ("HLT", "STP") and self._inject_code is not None:
            self._set_error(self._inject_code)
            self._inject_code = None
            return None
        if name == "*IDN?":
            return [self.idn]
        if name == "ERR?":
            code, self._error = self._error, 0
            return [str(code)]
        if name in ("POS?", "ONT?", "SVO?", "FRF?", "NLM?", "PLM?"):
            axes = self._axis_list(args)
            if axes is None:
                return None
            if name == "POS?":
                texts = [_fmt(v) for v in self._pose_at(t)[0]]
            elif name == "ONT?":
                texts = ["1" if f else "0" for f in self._on_target(t)]
            elif name == "SVO?":
                texts = ["1" if f else "0" for f in self._servo]
            elif name == "FRF?":
                texts = ["1" if self._referenced else "0"] * 6
            else:
                texts = [_fmt(v) for v in (self._lo if name == "NLM?" else self._hi)]
            return self._axis_reply(axes, texts)
        if name == "SAI?":
            return list(AXES)
        if name == "VEL?":
            return [_fmt(self._v_lin)]
        if name == "VMO?":
            values = self._pairs(args)
            if values is None:
                return None
            target = self._move.rep1.copy()
            for index, value in values.items():
                target[index] = value
            inside = bool(np.all((target >= self._lo) & (target <= self._hi)))
            return ["1" if inside else "0"]
        if name in ("MOV", "MVR"):
            self._cmd_move(t, args, relative=name == "MVR")
        elif name == "SVO":
            values = self._pairs(args, flag=True)
            if values is not None:
                if any(v == 0.0 for v in values.values()):
                    self._halt(t)
                for index, value in values.items():
                    self._servo[index] = value == 1.0
        elif name == "FRF":
            if self._axis_list(args) is None:
                return None
            if not self._servo.all():
                self._set_error(E_MOVE_WITHOUT_REF_OR_NO_SERVO)
                return None
            self._referenced = False
            self._start_move(t, np.zeros(6), extra_s=self.reference_s)
            self._ref_done_at = self._move.t1 + self.settle_s
        elif name == "VEL":
            self._cmd_velocity(args)
        elif name in ("HLT", "STP"):
            if self._axis_list(args) is not None:
                self._halt(t)
                self.halt_count += 1
                self._set_error(E_STOP)
        else:
            self._set_error(E_UNKNOWN_COMMAND)
        return None

    def _cmd_move(self, t: float, args: list[str], relative: bool) -> None:
        values = self._pairs(args)
        if values is None:
            return
        if not self._referenced or self._ref_done_at is not None or not self._servo.all():
            self._set_error(E_MOVE_WITHOUT_REF_OR_NO_SERVO)
            return
        target = self._move.rep1.copy()
        for index, value in values.items():
            target[index] = target[index] + value if relative else value
        if not np.all((target >= self._lo) & (target <= self._hi)):
            self._set_error(E_POS_OUT_OF_LIMITS)
            return
        self._start_move(t, target)

    def _cmd_velocity(self, args: list[str]) -> None:
        if len(args) != 1:
            self._set_error(E_PARAM_NR)
            return
        try:
            velocity = float(args[0])
        except ValueError:
            self._set_error(E_PARAM_SYNTAX)
            return
        if not (0.0 < velocity <= self._max_v_lin):
            self._set_error(E_VEL_OUT_OF_LIMITS)
            return
        self._v_lin = velocity

    def _single_byte(self, code: int) -> bytes | None:
        t = self._now(None)
        if code == 0x05:
            mask = sum(1 << i for i, moving in enumerate(self._moving_mask(t)) if moving)
            return f"{mask:X}\n".encode()
        if code == 0x07:
            return bytes([_BUSY if self._ref_done_at is not None else _READY]) + b"\n"
        self._halt(t)
        self.halt_count += 1
        self._set_error(E_STOP)
        return None

    def _feed(self, rx: bytearray, data: bytes) -> bytes:
        """Consume bytes from one connection; return the bytes to answer."""
        out = bytearray()
        for byte in data:
            if byte in _SINGLE_BYTE:
                with self._lock:
                    self.command_count += 1
                    reply = self._single_byte(byte)
                    if reply is not None:
                        out += self._emit(reply)
            elif byte == 0x0A:
                line = rx.decode("ascii", errors="replace").strip()
                rx.clear()
                if not line:
                    continue
                with self._lock:
                    self.command_count += 1
                    lines = self._execute(line)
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

    # ================================================================= server thread

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"w")

    def _drop(self, channels: set[str]) -> None:
        if "tcp" in channels:
            for conn in list(self._clients):
                conn.close()
            self._clients.clear()
        if "pty" in channels and self._pty is not None:
            self._pty.hang_up()
            self._pty_rx.clear()

    def _serve(self) -> None:
        while not self._stop.is_set():
            pty, listener = self._pty, self._listener
            watched: list = [self._wake_r, *self._clients]
            if pty is not None:
                watched.append(pty.fileno())
            if listener is not None:
                watched.append(listener)
            by_fd = {item if isinstance(item, int) else item.fileno(): item for item in watched}
            poller = select.poll()  # no FD_SETSIZE limit, unlike select()
            for fd in by_fd:
                poller.register(fd, select.POLLIN)
            for fd, _ in poller.poll(500):
                item = by_fd[fd]
                if item == self._wake_r:
                    os.read(self._wake_r, 256)
                elif pty is not None and item == pty.fileno():
                    reply = self._feed(self._pty_rx, pty.read())
                    if reply:
                        pty.write(reply)
                elif item is listener:
                    self._accept(listener)
                elif item in self._clients:
                    self._serve_client(item)
            if self._drop_pending:
                self._drop(self._drop_pending)
                self._drop_pending = set()
                self._drop_done.set()

    def _accept(self, listener: socket.socket) -> None:
        conn, _ = listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(1.0)
        self._clients[conn] = bytearray()

    def _serve_client(self, conn: socket.socket) -> None:
        try:
            data = conn.recv(4096)
            if data:
                reply = self._feed(self._clients[conn], data)
                if reply:
                    conn.sendall(reply)
                return
        except OSError as error:
            log.info("stage emulator: TCP client dropped: %s", error)
        self._clients.pop(conn, None)
        conn.close()
