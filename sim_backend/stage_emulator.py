"""Emulated six-axis hexapod controller speaking PI GCS 2.0 (a simulated C-887).

`StageEmulator` puts three parts together, each in its own module:
- `sim_backend.stage_motion.StageMotion`: the motion model (vector moves on `SimClock`
  seconds, soft limits, servo, referencing, seeded positioning errors);
- `sim_backend.gcs_interpreter.GcsInterpreter`: the GCS 2.0 dialect of docs/devices-stage.md
  (command lines and single bytes -> replies, error codes, reply faults);
- `sim_backend.stream_server.StreamServer`: a raw pty (`serve_pty`, a stable path a client
  opens with pyserial) and loopback TCP (`serve_tcp`), served from one daemon thread.
The real driver (`drivers.gcs_stage.GcsStage`) talks to it exactly as to a controller; the
bench queries (`actual_pose`, ...) and `inject` read and change it in-process, thread-safely.

Units: X, Y, Z in mm, U, V, W in degrees, velocities in mm/s and deg/s.
"""

from __future__ import annotations

from typing import Any

from sim_backend.clock import SimClock
from sim_backend.gcs_interpreter import REPLY_FAULTS, GcsInterpreter
from sim_backend.served import Served
from sim_backend.stage_motion import AXES, StageMotion
from sim_backend.stream_server import CHANNELS, StreamServer

FAULTS = (*REPLY_FAULTS, "drop_connection", "stuck_axis")


class StageEmulator(Served):
    """A simulated GCS 2.0 hexapod controller on a pty and a loopback TCP port.

    Its parts are `motion` (`StageMotion`) and `gcs` (`GcsInterpreter`, whose lock guards both).
    """

    def __init__(
        self,
        clock: SimClock,
        limits: dict[str, tuple[float, float]],
        idn: str = "(c)2026 Physik Instrumente (PI) GmbH & Co. KG, C-887 (simulated), 0, 1.0",
        **motion: Any,
    ) -> None:
        """`motion`: `StageMotion`'s keyword arguments (velocities, settle, resolution,
        accuracy, seed, referencing time); `idn`: the controller's *IDN? reply."""
        self.motion = StageMotion(clock, limits, **motion)
        self.gcs = GcsInterpreter(self.motion, idn)
        self._lock = self.gcs.lock
        self._server = StreamServer(self.gcs.feed, name="gcs-stage-emulator", pty_name="ttyGCS")

    # ================================================================= lifecycle

    def start(self) -> None:
        """Start the server thread (idempotent)."""
        self._server.start()

    def stop(self) -> None:
        """Stop the thread, close every client, socket, pty and pipe fd. Idempotent."""
        self._server.stop()

    def serve_pty(self) -> str:
        """Serve on a raw pseudo-terminal; returns the path a client opens (kept over hang-ups)."""
        return self._server.serve_pty()

    def serve_tcp(self, port: int = 0) -> int:
        """Serve GCS over TCP on 127.0.0.1:`port` (0: any free port); returns the real port."""
        return self._server.serve_tcp(port)

    # ================================================================= bench queries

    @property
    def clock(self) -> SimClock:
        return self.motion.clock

    def set_step(self, step: int) -> None:
        """Key the random positioning errors to procedure step `step`; restarts move_index."""
        with self._lock:
            self.motion.set_step(step)

    def actual_pose(self, t_sim: float | None = None) -> dict[str, float]:
        """True pose (mm, deg) at simulated time `t_sim` (default now), including the error."""
        with self._lock:
            _, true = self.motion.pose_at(self.motion.now(t_sim))
            return dict(zip(AXES, map(float, true)))

    def reported_pose(self, t_sim: float | None = None) -> dict[str, float]:
        """The pose the controller reports (POS?): on the resolution grid, without the error."""
        with self._lock:
            rep, _ = self.motion.pose_at(self.motion.now(t_sim))
            return dict(zip(AXES, map(float, rep)))

    def commanded_pose(self) -> dict[str, float]:
        """Current target pose (mm, deg) on the resolution grid."""
        with self._lock:
            return dict(zip(AXES, map(float, self.motion.target())))

    def is_moving(self, t_sim: float | None = None) -> bool:
        """True while any axis moves or referencing runs."""
        with self._lock:
            t = self.motion.now(t_sim)
            return bool(self.motion.moving_mask(t).any()) or self.motion.referencing

    @property
    def last_error(self) -> int:
        """The pending GCS error code (peek; ERR? would clear it)."""
        with self._lock:
            return self.gcs.error

    # ================================================================= faults

    def inject(self, fault: str, **kw: object) -> None:
        """Inject a fault (see `FAULTS` and docs/devices-stage.md).

        no_reply: execute commands but answer nothing, until `clear_faults`.
        garbled / truncated (n=1): corrupt / cut short the next n replies.
        error_code (code=1): the next set command is refused with that error code.
        drop_connection (channel="all"|"pty"|"tcp"): close TCP clients / hang up the pty.
        stuck_axis (axis="X"): the axis freezes where it is and never reaches its target.
        """
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; use one of {FAULTS}")
        if fault == "drop_connection":
            channel = str(kw.get("channel", "all"))
            self._server.drop(set(CHANNELS) if channel == "all" else {channel})
        elif fault == "stuck_axis":
            with self._lock:
                self.motion.stick(str(kw.get("axis", "X")))
        else:
            self.gcs.inject(fault, **{key: int(kw[key]) for key in ("n", "code") if key in kw})

    def clear_faults(self) -> None:
        """End every injected fault; a stuck axis resumes its move."""
        with self._lock:
            self.gcs.clear_faults()
            self.motion.release()
