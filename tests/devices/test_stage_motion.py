"""The stage motion model on its own: no pty, no protocol, time set by hand (simulated s)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_backend.stage_motion import AXES, StageMotion

LIMITS = {"X": (-10.0, 10.0), "Y": (-5.0, 5.0)}


class ManualClock:
    """A clock that stands still until the test moves it (simulated seconds)."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


def pose(**axes: float) -> np.ndarray:
    return np.array([axes.get(axis, 0.0) for axis in AXES])


def pose_error(motion: StageMotion, t: float) -> np.ndarray:
    """True minus reported pose at `t` (mm, deg)."""
    rep, true = motion.pose_at(t)
    return true - rep


def ready_motion(clock: ManualClock, **kw) -> StageMotion:
    """Servo on and referenced at 0 (referencing from 0 takes reference_s + settle_s)."""
    motion = StageMotion(clock, LIMITS, **kw)
    motion.set_servo(clock.t, dict.fromkeys(range(6), True))
    motion.reference(clock.t)
    clock.t += motion.reference_s + motion.settle_s
    motion.now()
    assert motion.referenced and motion.ready_to_move()
    return motion


def test_vector_move_timing_and_settling() -> None:
    clock = ManualClock()
    motion = ready_motion(clock, velocity_mm_s=5.0, velocity_deg_s=2.0, settle_s=0.05)
    t0 = clock.t
    # |dXYZ| = 5 mm -> 1.0 s at 5 mm/s; |dUVW| = 1 deg -> 0.5 s at 2 deg/s: the move takes 1.0 s
    motion.move_to(t0, pose(X=3.0, Y=4.0, U=1.0))
    half, _ = motion.pose_at(t0 + 0.5)
    np.testing.assert_allclose(half, pose(X=1.5, Y=2.0, U=0.5), atol=1e-12)
    assert list(motion.moving_mask(t0 + 0.5)) == [True, True, False, True, False, False]
    assert not motion.moving_mask(t0 + 1.0).any()
    assert not motion.on_target(t0 + 1.04).any()
    assert motion.on_target(t0 + 1.05).all()
    np.testing.assert_allclose(motion.target(), pose(X=3.0, Y=4.0, U=1.0), atol=1e-12)


def test_rotation_dominated_move_and_velocity_keeps_the_ratio() -> None:
    clock = ManualClock()
    motion = ready_motion(clock, velocity_mm_s=5.0, velocity_deg_s=2.0)
    assert motion.velocity_allowed(25.0) and not motion.velocity_allowed(25.1)
    assert not motion.velocity_allowed(0.0)
    motion.set_velocity(2.5)  # v_rot follows: 1 deg/s
    assert motion.velocity_mm_s == 2.5
    t0 = clock.t
    motion.move_to(t0, pose(X=0.5, W=3.0))  # 0.2 s linear, 3.0 s rotation
    assert motion.moving_mask(t0 + 2.99)[5]
    assert not motion.moving_mask(t0 + 3.0).any()


def test_reported_pose_is_on_the_resolution_grid() -> None:
    clock = ManualClock()
    motion = ready_motion(clock, resolution_mm=1e-5, resolution_deg=1e-6, accuracy_mm=0.0)
    motion.move_to(clock.t, pose(X=1.234567891, V=0.12345678))
    clock.t += 10.0
    rep, true = motion.pose_at(clock.t)
    assert rep[0] == pytest.approx(1.23457, abs=1e-12)
    assert rep[4] == pytest.approx(0.123457, abs=1e-12)
    assert true[0] == pytest.approx(1.23457, abs=1e-12)  # accuracy 0: true = the grid target


def test_positioning_error_is_keyed_to_seed_step_and_move_index() -> None:
    """Docs: error = default_rng(SeedSequence([seed, step, move_index])).normal(0, accuracy)."""
    accuracy = np.array([6e-5] * 3 + [3e-5] * 3)

    def errors(seed: int, step: int, n_moves: int) -> list[np.ndarray]:
        clock = ManualClock()
        motion = ready_motion(clock, seed=seed, accuracy_mm=6e-5, accuracy_deg=3e-5)
        motion.set_step(step)
        out = []
        for i in range(n_moves):
            motion.move_to(clock.t, pose(X=0.1 * (i + 1)))
            clock.t += 10.0
            out.append(pose_error(motion, clock.t))
        return out

    first = errors(seed=3, step=2, n_moves=3)
    for index, error in enumerate(first):
        draw = np.random.default_rng(np.random.SeedSequence([3, 2, index])).normal(0.0, 1.0, 6)
        np.testing.assert_allclose(error, draw * accuracy, rtol=1e-9, atol=1e-15)
    again = errors(seed=3, step=2, n_moves=3)
    # bit-exact: keyed randomness on one machine: exact by design
    np.testing.assert_array_equal(np.array(first), np.array(again))
    other_step = errors(seed=3, step=4, n_moves=1)[0]
    assert not np.allclose(other_step, first[0])


def test_positioning_error_spread_matches_the_accuracy() -> None:
    clock = ManualClock()
    motion = ready_motion(clock, seed=5, accuracy_mm=6e-5, accuracy_deg=6e-5)
    errors = []
    for i in range(600):
        motion.move_to(clock.t, pose(X=0.001 * (i % 7)))
        clock.t += 1.0
        errors.append(pose_error(motion, clock.t) / 6e-5)
    spread = float(np.std(np.array(errors)))
    # 3600 unit-normal draws: the sample std has sigma ~ 1/sqrt(2 * 3600) = 0.012; 4 sigma bound
    assert abs(spread - 1.0) < 0.05


def test_set_step_restarts_the_move_index() -> None:
    clock = ManualClock()
    motion = ready_motion(clock, seed=1)
    motion.set_step(7)
    motion.move_to(clock.t, pose(Y=1.0))
    clock.t += 10.0
    first = pose_error(motion, clock.t)
    motion.move_to(clock.t, pose(Y=2.0))
    motion.set_step(7)
    motion.move_to(clock.t, pose(Y=1.0))
    clock.t += 10.0
    # bit-exact: keyed randomness on one machine: exact by design
    np.testing.assert_array_equal(pose_error(motion, clock.t), first)


def test_referencing_needs_its_time_and_a_halt_leaves_the_stage_unreferenced() -> None:
    clock = ManualClock()
    motion = StageMotion(clock, LIMITS, velocity_mm_s=5.0, reference_s=1.0, settle_s=0.05)
    assert not motion.referenced and not motion.ready_to_move()
    motion.set_servo(0.0, dict.fromkeys(range(6), True))
    assert not motion.ready_to_move()  # servo on, not referenced
    motion.reference(0.0)
    assert motion.referencing
    motion.now(1.04)
    assert motion.referencing and not motion.referenced
    motion.now(1.05)
    assert motion.referenced and not motion.referencing

    motion.reference(2.0)
    motion.halt(2.5)
    assert not motion.referencing and not motion.referenced
    motion.now(10.0)
    assert not motion.referenced


def test_servo_off_halts_and_blocks_moves() -> None:
    clock = ManualClock()
    motion = ready_motion(clock)
    t0 = clock.t
    motion.move_to(t0, pose(X=5.0))  # 1.0 s
    motion.set_servo(t0 + 0.4, {2: False})
    assert not motion.ready_to_move()
    assert not motion.moving_mask(t0 + 0.5).any()
    assert motion.target()[0] == pytest.approx(2.0, abs=1e-9)


def test_soft_limits_and_default_workspace() -> None:
    motion = StageMotion(ManualClock(), LIMITS)
    # bit-exact: configured limits passed through: exact
    np.testing.assert_array_equal(motion.lower_limits, [-10.0, -5.0, -50.0, -30.0, -30.0, -30.0])
    np.testing.assert_array_equal(motion.upper_limits, [10.0, 5.0, 50.0, 30.0, 30.0, 30.0])
    assert motion.inside_limits(pose(X=10.0, Y=-5.0, Z=50.0, W=-30.0))
    assert not motion.inside_limits(pose(X=10.0000001))
    assert not motion.inside_limits(pose(U=30.5))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"limits": {"Q": (0.0, 1.0)}}, "unknown stage axes"),
        ({"limits": {"X": (1.0, 1.0)}}, "limits of X"),
        ({"limits": {}, "velocity_mm_s": 30.0}, "velocities"),
        ({"limits": {}, "velocity_deg_s": 0.0}, "velocities"),
        ({"limits": {}, "resolution_mm": 0.0}, "resolutions"),
        ({"limits": {}, "accuracy_deg": -1e-6}, "accuracies"),
    ],
)
def test_bad_parameters_are_refused(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        StageMotion(ManualClock(), **kwargs)


def test_stuck_axis_freezes_and_resumes_on_release() -> None:
    clock = ManualClock()
    motion = ready_motion(clock, velocity_mm_s=5.0, settle_s=0.05)
    t0 = clock.t
    motion.move_to(t0, pose(X=5.0, Y=-2.0))  # sqrt(29) mm: 1.077 s
    clock.t = t0 + 0.5385  # halfway
    motion.stick("X")
    rep, _ = motion.pose_at(t0 + 100.0)
    assert rep[0] == pytest.approx(2.5, abs=1e-4)
    assert rep[1] == pytest.approx(-2.0, abs=1e-9)
    assert list(motion.moving_mask(t0 + 100.0)) == [True, False, False, False, False, False]
    assert list(motion.on_target(t0 + 100.0)) == [False, True, True, True, True, True]

    clock.t = t0 + 100.0
    motion.release()  # 2.5 mm left at 5 mm/s: arrives 0.5 s later
    assert motion.moving_mask(clock.t + 0.49)[0]
    assert not motion.moving_mask(clock.t + 0.501).any()
    assert not motion.on_target(clock.t + 0.54).any()
    assert motion.on_target(clock.t + 0.551).all()
    assert motion.pose_at(clock.t + 0.501)[0][0] == pytest.approx(5.0, abs=1e-9)
    with pytest.raises(ValueError):
        motion.stick("Q")
