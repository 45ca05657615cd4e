"""Motion model of a six-axis hexapod (a simulated PI C-887), on simulated seconds of `SimClock`.

- A move is a vector move: all axes start together and arrive together after
  ``max(|dXYZ| / v_lin, |dUVW| / v_rot)`` and are on target ``settle_s`` later.
- The *reported* position (what POS? says) sits on the resolution grid; the *true* position
  adds a random positioning error drawn once per move from
  ``default_rng(SeedSequence([seed, step, move_index]))`` (normal, sigma = accuracy), so a
  resumed run that restarts a step repeats its errors exactly.
- Start state: servo off, not referenced, at 0. Referencing moves to 0 in the travel time plus
  `reference_s` and completes once settled; a halt during it leaves the stage unreferenced.
- A stuck axis freezes where it is until released; then it resumes its move.

Units: X, Y, Z in mm, U, V, W in degrees; velocities in mm/s and deg/s. The platform velocity
v_lin is settable; v_rot keeps the constructor's deg/s per mm/s ratio. Axes missing from
`limits` get the default workspace (+-50 mm, +-30 deg). Pose arrays are ordered as `AXES`.
The model knows no protocol and is not thread-safe: its caller (the GCS interpreter) checks
a command's preconditions (`ready_to_move`, `inside_limits`, `velocity_allowed`) and locks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_backend.clock import SimClock

AXES: tuple[str, ...] = ("X", "Y", "Z", "U", "V", "W")
DEFAULT_LIMIT_MM = 50.0
DEFAULT_LIMIT_DEG = 30.0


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


class StageMotion:
    """Positions, velocities, soft limits, servo, referencing and repeatability of the stage."""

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
        self.lower_limits, self.upper_limits = np.array(lo), np.array(hi)
        self._res = np.array([resolution_mm] * 3 + [resolution_deg] * 3)
        self._acc = np.array([accuracy_mm] * 3 + [accuracy_deg] * 3)
        self._rot_per_lin = velocity_deg_s / velocity_mm_s
        self._v_lin = float(velocity_mm_s)
        self.max_velocity_mm_s = float(max_velocity_mm_s)
        self.settle_s = float(settle_s)
        self.reference_s = float(reference_s)
        self.seed = int(seed)

        self.servo = np.zeros(6, dtype=bool)
        self._referenced = False
        self._ref_done_at: float | None = None
        zero = np.zeros(6)
        t = clock.now()
        self._move = _Move(t, t, zero, zero, zero, zero)
        self._stuck: dict[int, tuple[float, float]] = {}
        self._step = 0
        self._move_index = 0

    # ---------------------------------------------------------------- time and state

    def now(self, t_sim: float | None = None) -> float:
        """`t_sim` (default: the clock's now), after completing a referencing that has ended."""
        t = self.clock.now() if t_sim is None else float(t_sim)
        if self._ref_done_at is not None and t >= self._ref_done_at:
            self._referenced = True
            self._ref_done_at = None
        return t

    @property
    def referenced(self) -> bool:
        return self._referenced

    @property
    def referencing(self) -> bool:
        """True from FRF until it has settled (as of the last `now`)."""
        return self._ref_done_at is not None

    @property
    def velocity_mm_s(self) -> float:
        """Platform velocity v_lin (mm/s)."""
        return self._v_lin

    def target(self) -> np.ndarray:
        """The commanded pose (mm, deg) on the resolution grid (a copy)."""
        return self._move.rep1.copy()

    def set_step(self, step: int) -> None:
        """Key the random positioning errors to procedure step `step`; restarts move_index."""
        self._step = int(step)
        self._move_index = 0

    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(reported pose on the resolution grid, true pose) at simulated time `t`."""
        rep, true = self._move.at(t)
        rep = np.round(rep / self._res) * self._res
        for index, (frozen_rep, frozen_true) in self._stuck.items():
            rep[index], true[index] = frozen_rep, frozen_true
        return rep, true

    def moving_mask(self, t: float) -> np.ndarray:
        """Per axis: displaced by the current move and not yet arrived (a stuck axis: never)."""
        move = self._move
        mask = (move.rep1 != move.rep0) & (t < move.t1)
        for index, (frozen_rep, _) in self._stuck.items():
            mask[index] = move.rep1[index] != frozen_rep
        return mask

    def on_target(self, t: float) -> np.ndarray:
        """Per axis: arrived and settled (`settle_s` after arrival)."""
        settled = t >= self._move.t1 + self.settle_s
        flags = np.full(6, settled)
        for index, (frozen_rep, _) in self._stuck.items():
            flags[index] = settled and self._move.rep1[index] == frozen_rep
        return flags

    # ---------------------------------------------------------------- preconditions

    def ready_to_move(self) -> bool:
        """Referenced, not referencing, servo on for every axis."""
        return self._referenced and self._ref_done_at is None and bool(self.servo.all())

    def inside_limits(self, target: np.ndarray) -> bool:
        """Every axis of `target` (mm, deg) inside the soft limits (bounds included)."""
        return bool(np.all((target >= self.lower_limits) & (target <= self.upper_limits)))

    def velocity_allowed(self, velocity_mm_s: float) -> bool:
        return 0.0 < velocity_mm_s <= self.max_velocity_mm_s

    # ---------------------------------------------------------------- actions

    def move_to(self, t: float, target: np.ndarray, extra_s: float = 0.0) -> None:
        """Start a vector move at `t` to `target` (rounded to the grid), `extra_s` longer."""
        rep0, true0 = self.pose_at(t)
        rep1 = np.round(target / self._res) * self._res
        seq = np.random.SeedSequence([self.seed, self._step, self._move_index])
        self._move_index += 1
        true1 = rep1 + np.random.default_rng(seq).normal(0.0, 1.0, 6) * self._acc
        self._move = _Move(t, t + self._duration(rep1 - rep0) + extra_s, rep0, rep1, true0, true1)

    def reference(self, t: float) -> None:
        """Start referencing: move to 0 in the travel time plus `reference_s`, then settle."""
        self._referenced = False
        self.move_to(t, np.zeros(6), extra_s=self.reference_s)
        self._ref_done_at = self._move.t1 + self.settle_s

    def set_servo(self, t: float, states: dict[int, bool]) -> None:
        """Switch the servo of axes (index -> on); switching any axis off halts first."""
        if not all(states.values()):
            self.halt(t)
        for index, on in states.items():
            self.servo[index] = on

    def set_velocity(self, velocity_mm_s: float) -> None:
        """Set v_lin (check `velocity_allowed` first)."""
        self._v_lin = float(velocity_mm_s)

    def halt(self, t: float) -> None:
        """Stop every axis where it is at `t`: the target becomes that pose; ends referencing."""
        rep, true = self.pose_at(t)
        self._move = _Move(t, t, rep, rep.copy(), true, true.copy())
        if self._ref_done_at is not None:
            self._ref_done_at = None
            self._referenced = False

    def stick(self, axis: str) -> None:
        """Freeze `axis` where it is now; its move never finishes until `release`."""
        index = AXES.index(axis)
        rep, true = self.pose_at(self.clock.now())
        self._stuck[index] = (float(rep[index]), float(true[index]))

    def release(self) -> None:
        """Unfreeze every stuck axis: the move resumes from where it is to the same target."""
        if not self._stuck:
            return
        t = self.clock.now()
        rep, true = self.pose_at(t)
        self._stuck.clear()
        target = self._move
        self._move = _Move(
            t, t + self._duration(target.rep1 - rep), rep, target.rep1, true, target.true1
        )

    def _duration(self, delta: np.ndarray) -> float:
        v_rot = self._v_lin * self._rot_per_lin
        return max(
            float(np.linalg.norm(delta[:3])) / self._v_lin, float(np.linalg.norm(delta[3:])) / v_rot
        )
