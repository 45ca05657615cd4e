"""Real processes: SIGKILL mid-run then resume; SIGTERM / SIGINT -> aborted in safe state."""

from __future__ import annotations

import signal

import pytest

from procedures.engine import run_procedure
from station.runfile import Run

from .conftest import CHILD_POINTS, assert_same_run, checkpoints
from .fakes import FakeBench
from .procs import ScanProcedure

N_STEPS = CHILD_POINTS + 2  # locate + dark + scan points


def test_sigkill_loses_at_most_the_step_in_progress_and_resume_equals_uninterrupted(
    child_factory, reference_run
):
    child = child_factory("--move-sleep", "0.1")
    child.wait_for_checkpoints(4)
    child.signal(signal.SIGKILL)
    assert child.wait() == -signal.SIGKILL

    run = Run.open(child.run_dir)
    assert run.status() == "crashed"
    done = checkpoints(child.run_dir)
    assert done == list(range(1, len(done) + 1))
    assert 4 <= len(done) < N_STEPS, "the kill must land mid-run"
    started = [e["index"] for e in run.events() if e["event"] == "step"]
    # every checkpointed step is on disk; at most the one step in progress is missing
    assert run.n_steps >= len(done)
    assert len(started) - run.n_steps <= 1
    for record in run.steps():
        # bit-exact: resume exactness: uint16 frames of keyed noise on one machine
        assert record.frames.tobytes() == reference_run.step(record.index).frames.tobytes()

    bench = FakeBench()
    stored = run.n_steps
    outcome = run_procedure(ScanProcedure(n_points=CHILD_POINTS), bench, child.run_dir, resume=True)
    assert outcome.status == "success", outcome.message
    # the stored steps were fed back without device action
    assert bench.steps_begun == list(range(stored + 1, N_STEPS + 1))
    run = Run.open(child.run_dir)
    assert run.status() == "success"
    assert_same_run(run, reference_run)
    starts = [e for e in run.events() if e["event"] == "start"]
    assert [s["resume"] for s in starts] == [False, True]
    assert starts[1]["first_step"] == stored + 1


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_aborts_in_safe_state_with_steps_intact(child_factory, reference_run, sig):
    child = child_factory("--move-sleep", "0.1")
    child.wait_for_checkpoints(3)
    child.signal(sig)
    assert child.wait() == 2, child.output()  # child exit code for "aborted"

    run = Run.open(child.run_dir)
    assert run.status() == "aborted"
    stop = run.last_stop()
    assert stop["status"] == "aborted"
    assert sig.name in stop["message"]
    state = child.device_state()
    assert state["shutter_open"] is False
    assert state["moving"] is False
    assert state["safe_state_calls"] == 1
    assert state["halts"] >= 1
    kinds = [e["event"] for e in run.events()]
    assert kinds.index("safe_state") < kinds.index("stop")
    assert 3 <= run.n_steps < N_STEPS
    for record in run.steps():
        # bit-exact: resume exactness: uint16 frames of keyed noise on one machine
        assert record.frames.tobytes() == reference_run.step(record.index).frames.tobytes()
    assert "aborted" in child.output()
