"""Progress displays: plain lines for CI, rich on a terminal, ETA arithmetic."""

from __future__ import annotations

import io
import threading

import pytest
from rich.console import Console

from procedures.engine import run_procedure
from procedures.progress import (
    EtaTracker,
    PlainProgress,
    QuietProgress,
    RichProgress,
    format_duration,
    make_progress,
)

from .fakes import FakeBench
from .procs import ScanProcedure


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_eta_scales_modelled_durations_by_measured_wall_time():
    clock = FakeClock()
    eta = EtaTracker(total_steps=4, estimated_s=40.0, clock=clock)
    assert eta.run_eta_s() == 40.0  # nothing measured yet: modelled duration
    eta.step_started(10.0)
    clock.t = 1.0  # the bench runs 10 x faster than modelled (a simulator)
    assert eta.step_eta_s() == pytest.approx(9.0)
    eta.step_done(10.0, replayed=False)
    assert eta.run_eta_s() == pytest.approx(3.0)
    eta.step_done(10.0, replayed=True)  # replayed from disk: no time, no scale
    assert eta.run_eta_s() == pytest.approx(2.0)
    assert eta.step_eta_s() is None


def test_format_duration():
    assert format_duration(5) == "0:05"
    assert format_duration(3725) == "1:02:05"
    assert format_duration(None) == "--:--"


def test_plain_progress_one_line_per_step(tmp_path):
    out = io.StringIO()
    run_procedure(
        ScanProcedure(n_points=2), FakeBench(), tmp_path / "run", progress=PlainProgress(out)
    )
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("Fake scan: 4 steps")
    steps = [line for line in lines if line.startswith("[")]
    assert [line.split("]")[0] for line in steps] == ["[1/4", "[2/4", "[3/4", "[4/4"]
    assert all("elapsed" in line and "eta" in line and "ADU" in line for line in steps)
    assert lines[-1].startswith("success:")


def test_rich_progress_runs_and_stops_its_thread(tmp_path):
    threads = threading.active_count()
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=120)
    outcome = run_procedure(
        ScanProcedure(n_points=2), FakeBench(), tmp_path / "run", progress=RichProgress(console)
    )
    assert outcome.status == "success"
    assert "success" in out.getvalue() and "4/4" in out.getvalue()
    assert threading.active_count() == threads


def test_make_progress_modes():
    assert isinstance(make_progress("auto", io.StringIO()), PlainProgress)  # not a terminal
    assert isinstance(make_progress("quiet"), QuietProgress)
    with pytest.raises(ValueError):
        make_progress("loud")
