"""GcsStage against the emulator through the real pseudo-terminal and loopback TCP channels."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from drivers.gcs_stage import GcsStage
from sim_backend.clock import SimClock
from sim_backend.stage_emulator import StageEmulator
from station.errors import DeviceFault, DeviceTimeout

LIMITS = {"X": (-10.0, 10.0), "Y": (-10.0, 10.0), "Z": (-5.0, 5.0), "U": (-8.0, 8.0)}
TIME_SCALE = 1000.0


@pytest.fixture
def emulator():
    emu = StageEmulator(SimClock(TIME_SCALE), LIMITS, seed=7)
    yield emu
    emu.stop()


def _connect(emu: StageEmulator, channel: str) -> GcsStage:
    url = emu.serve_pty() if channel == "pty" else f"socket://127.0.0.1:{emu.serve_tcp()}"
    stage = GcsStage(url, timeout_s=1.0, poll_s=0.002)
    stage.connect()
    return stage


@pytest.fixture(params=["pty", "tcp"])
def stage(request, emulator):
    stage = _connect(emulator, request.param)
    yield stage
    stage.close()


@pytest.fixture
def ready_stage(stage):
    stage.reference(timeout_s=5.0)
    return stage


def test_identify(stage) -> None:
    assert stage.identify().startswith("(c)2026 Physik Instrumente (PI) GmbH & Co. KG, C-887")


def test_reference_homes_every_axis(stage, emulator) -> None:
    assert not stage.is_referenced()
    stage.reference(timeout_s=5.0)
    assert stage.is_referenced() and stage.is_ready()
    assert stage.servo_state() == dict.fromkeys("XYZUVW", True)
    assert stage.position() == dict.fromkeys("XYZUVW", 0.0)


def test_move_before_reference_fails_without_motion(stage, emulator) -> None:
    stage.set_servo(True)
    with pytest.raises(DeviceFault) as info:
        stage.move_absolute({"X": 1.0})
    assert info.value.code == 5
    assert "reference" in str(info.value)
    assert emulator.commanded_pose()["X"] == 0.0 and not emulator.is_moving()


def test_move_with_servo_off_fails(ready_stage, emulator) -> None:
    ready_stage.set_servo(False)
    with pytest.raises(DeviceFault) as info:
        ready_stage.move_relative({"Y": 0.5})
    assert info.value.code == 5
    assert emulator.commanded_pose()["Y"] == 0.0


def test_absolute_and_relative_moves_land_on_the_resolution_grid(ready_stage, emulator) -> None:
    ready_stage.move_absolute({"X": 1.234567891, "U": -0.5})
    ready_stage.wait_on_target(timeout_s=2.0)
    ready_stage.move_relative({"X": 0.1, "Z": -0.2})
    ready_stage.wait_on_target(timeout_s=2.0)
    pos = ready_stage.position()
    assert pos["X"] == pytest.approx(1.33457, abs=1e-9)  # 1e-5 mm resolution
    assert pos["Z"] == pytest.approx(-0.2, abs=1e-9)
    assert pos["U"] == pytest.approx(-0.5, abs=1e-9)
    assert all(ready_stage.on_target().values())
    true = emulator.actual_pose()
    for axis in "XYZ":  # accuracy 6e-5 mm: well inside 8 sigma
        assert abs(true[axis] - pos[axis]) < 8 * 6e-5
    assert true["X"] != pos["X"]


def test_limits_are_reported_and_enforced(ready_stage, emulator) -> None:
    limits = ready_stage.soft_limits()
    assert limits["X"] == (-10.0, 10.0) and limits["U"] == (-8.0, 8.0)
    assert limits["V"] == (-30.0, 30.0)  # default workspace for unlisted axes
    assert ready_stage.can_move({"X": 9.0}) and not ready_stage.can_move({"X": 10.5})
    with pytest.raises(DeviceFault) as info:
        ready_stage.move_absolute({"X": 2.0, "Z": 5.5})
    assert info.value.code == 7 and info.value.meaning == "Position out of limits"
    assert emulator.commanded_pose()["X"] == 0.0 and not emulator.is_moving()
    with pytest.raises(DeviceFault) as info:
        ready_stage.command("MOV Q 1.0")
    assert info.value.code == 15
    with pytest.raises(DeviceFault) as info:
        ready_stage.command("FOO 1")
    assert info.value.code == 2


def test_halt_stops_a_long_move_and_clears_error_10(ready_stage, emulator) -> None:
    ready_stage.set_velocity(0.002)  # 9 mm take 4500 s simulated = 4.5 s real
    ready_stage.move_absolute({"X": 9.0})
    assert ready_stage.moving_axes()["X"]
    assert not ready_stage.on_target()["X"]
    ready_stage.halt()
    assert ready_stage.last_error() == 0
    assert not emulator.is_moving() and emulator.gcs.halt_count == 1
    stopped = ready_stage.position()["X"]
    assert 0.0 < stopped < 9.0
    assert emulator.commanded_pose()["X"] == pytest.approx(stopped, abs=1e-9)
    assert not any(ready_stage.moving_axes().values())


def test_velocity_sets_the_duration_of_a_move(ready_stage, emulator) -> None:
    ready_stage.set_velocity(0.01)
    assert ready_stage.velocity() == pytest.approx(0.01)
    t_before = emulator.clock.now()
    ready_stage.move_absolute({"X": 1.0})
    t_after = emulator.clock.now()
    # the move started between t_before and t_after; 10 s later it has done 0.1 mm
    x = emulator.reported_pose(t_after + 10.0)["X"]
    assert 0.1 - 1e-5 <= x <= 0.01 * (10.0 + t_after - t_before) + 1e-5
    with pytest.raises(DeviceFault) as info:
        ready_stage.set_velocity(100.0)
    assert info.value.code == 8


def test_referencing_keeps_the_controller_busy(emulator) -> None:
    slow = StageEmulator(SimClock(TIME_SCALE), LIMITS, reference_s=400.0)
    try:
        stage = _connect(slow, "pty")
        stage.set_servo(True)
        stage.command("FRF")
        assert stage.is_ready() is False
        assert stage.is_referenced() is False
        with pytest.raises(DeviceFault) as info:
            stage.move_absolute({"X": 1.0})
        assert info.value.code == 5
        stage.reference(timeout_s=5.0)
        assert stage.is_ready() and stage.is_referenced()
        stage.close()
    finally:
        slow.stop()


def test_wait_on_target_times_out_on_a_stuck_axis(ready_stage, emulator) -> None:
    emulator.inject("stuck_axis", axis="Y")
    ready_stage.move_absolute({"X": 1.0, "Y": 1.0})
    with pytest.raises(DeviceTimeout, match="axes Y not on target") as info:
        ready_stage.wait_on_target(timeout_s=0.2)
    assert "obstruction" in str(info.value)
    assert ready_stage.moving_axes()["Y"] and not ready_stage.moving_axes()["X"]
    emulator.clear_faults()
    ready_stage.wait_on_target(timeout_s=2.0)
    assert ready_stage.position()["Y"] == pytest.approx(1.0, abs=1e-9)


def test_positioning_error_is_keyed_by_seed_step_and_move() -> None:
    def run(seed: int, steps: list[int]) -> list[dict[str, float]]:
        emu = StageEmulator(SimClock(TIME_SCALE), LIMITS, seed=seed)
        try:
            stage = _connect(emu, "pty")
            stage.reference(timeout_s=5.0)
            poses = []
            for step in steps:
                emu.set_step(step)
                stage.move_absolute({"X": 0.5})
                stage.move_absolute({"X": 1.0})
                stage.wait_on_target(timeout_s=2.0)
                poses.append(emu.actual_pose())
            stage.close()
            return poses
        finally:
            emu.stop()

    first = run(3, [4, 5, 4])
    assert first == run(3, [4, 5, 4])
    assert first[0] == first[2]  # same step, same move index: same error
    assert first[0] != first[1]
    assert run(4, [4])[0] != first[0]


def test_positioning_error_statistics(ready_stage, emulator) -> None:
    """The true-minus-reported error is normal with sigma = accuracy (4-sigma bounds)."""
    n_moves = 300
    errors = []
    for index in range(n_moves):
        ready_stage.move_absolute({"X": 0.001 * (index % 7), "U": 0.01 * (index % 5)})
        ready_stage.wait_on_target(timeout_s=2.0)
        true, reported = emulator.actual_pose(), emulator.reported_pose()
        errors.append([true[a] - reported[a] for a in "XYZUVW"])
    linear = np.array(errors)[:, :3].ravel()
    rotary = np.array(errors)[:, 3:].ravel()
    for sample, sigma in ((linear, 6e-5), (rotary, 6e-5)):
        n = sample.size
        assert abs(sample.mean()) < 4 * sigma / math.sqrt(n)
        assert abs(sample.std(ddof=1) / sigma - 1.0) < 4 / math.sqrt(2 * (n - 1))


def test_two_threads_share_one_stage(ready_stage) -> None:
    failures: list[BaseException] = []

    def worker(axis: str) -> None:
        try:
            for index in range(100):
                pos = ready_stage.position()
                assert set(pos) == set("XYZUVW")
                ready_stage.move_absolute({axis: 0.001 * index})
        except BaseException as error:  # noqa: BLE001 - reported below
            failures.append(error)

    threads = [threading.Thread(target=worker, args=(axis,)) for axis in "XY"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=20.0)
    assert not failures
    ready_stage.wait_on_target(timeout_s=2.0)
    assert ready_stage.position()["X"] == pytest.approx(0.099, abs=1e-9)


def test_pty_and_tcp_serve_the_same_controller(emulator) -> None:
    by_pty, by_tcp = _connect(emulator, "pty"), _connect(emulator, "tcp")
    try:
        by_pty.reference(timeout_s=5.0)
        by_tcp.move_absolute({"Z": 0.25})
        by_tcp.wait_on_target(timeout_s=2.0)
        assert by_pty.position()["Z"] == pytest.approx(0.25, abs=1e-9)
    finally:
        by_pty.close()
        by_tcp.close()
