"""Shared fixtures and helpers of the engine tests."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from procedures.engine import run_procedure
from station.runfile import Run

from .fakes import FakeBench
from .procs import ScanProcedure

REPO = Path(__file__).resolve().parents[2]
TESTS = REPO / "tests"
CHILD_POINTS = 12


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory) -> Run:
    """An uninterrupted run of the child's procedure (same seed and params)."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    outcome = run_procedure(ScanProcedure(n_points=CHILD_POINTS), FakeBench(), run_dir)
    assert outcome.status == "success", outcome.message
    return Run.open(run_dir)


def assert_same_run(run: Run, reference: Run) -> None:
    """Same steps (frames byte for byte, poses, requests) and the same results."""
    assert run.n_steps == reference.n_steps
    for mine, ref in zip(run.steps(), reference.steps(), strict=True):
        assert mine.frames.dtype == ref.frames.dtype == np.uint16
        # bit-exact: resume exactness: uint16 frames of keyed noise on one machine
        assert mine.frames.tobytes() == ref.frames.tobytes(), f"step {mine.index} frames differ"
        assert mine.request == ref.request
        assert mine.meta == ref.meta
        assert mine.pose_readback == ref.pose_readback
        assert mine.roi == ref.roi
    assert run.read_results() == reference.read_results()


def checkpoints(run_dir: Path) -> list[int]:
    path = run_dir / "events.jsonl"
    if not path.exists():
        return []
    found = []
    for line in path.read_text().splitlines():
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            continue
        if event.get("event") == "checkpoint":
            found.append(event["index"])
    return found


class Child:
    """The fake scan running in a child process (`engine.child_run`)."""

    def __init__(self, tmp_path: Path, *extra: str) -> None:
        self.run_dir = tmp_path / "run"
        self.state_file = tmp_path / "devices.json"
        self.out = open(tmp_path / "child.out", "w")  # noqa: SIM115 - closed in wait()
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), str(REPO)]))
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "engine.child_run",
                str(self.run_dir),
                str(self.state_file),
                "--n-points",
                str(CHILD_POINTS),
                *extra,
            ],
            cwd=REPO,
            env=env,
            stdout=self.out,
            stderr=subprocess.STDOUT,
        )

    def wait_for_checkpoints(self, n: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while len(checkpoints(self.run_dir)) < n:
            if self.proc.poll() is not None:
                raise AssertionError(f"child ended early: {self.output()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no {n} checkpoints after {timeout_s} s: {self.output()}")
            time.sleep(0.01)

    def signal(self, sig: signal.Signals) -> None:
        self.proc.send_signal(sig)

    def wait(self, timeout_s: float = 30.0) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        finally:
            self.out.close()

    def output(self) -> str:
        if not self.out.closed:
            self.out.flush()
        return (self.run_dir.parent / "child.out").read_text()

    def device_state(self) -> dict:
        return json.loads(self.state_file.read_text())

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.wait()


@pytest.fixture
def child_factory(tmp_path):
    """Start child processes; each is killed and reaped at teardown if still alive."""
    children: list[Child] = []

    def start(*extra: str) -> Child:
        child = Child(tmp_path, *extra)
        children.append(child)
        return child

    yield start
    for child in children:
        child.kill()
