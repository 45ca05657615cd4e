"""The engine reports each step's current action, and the analysis's, to the progress display."""

from __future__ import annotations

from procedures.engine import run_procedure
from procedures.progress import QuietProgress, report_action, reporting_actions

from .fakes import FakeBench
from .procs import ScanProcedure


class Recording(QuietProgress):
    """Records (step under way, action) pairs."""

    def __init__(self) -> None:
        self.step: int | None = None
        self.actions: list[tuple[int | None, str]] = []

    def step_started(self, index: int, label: str, estimated_s: float) -> None:
        self.step = index

    def step_done(self, index: int, estimated_s: float, summary: str, replayed: bool) -> None:
        self.step = None

    def action(self, text: str) -> None:
        self.actions.append((self.step, text))


class Analysing(ScanProcedure):
    def analyze(self, run):
        report_action("fitting the curve")
        return super().analyze(run)


def test_each_phase_of_a_step_and_of_the_analysis_is_reported(tmp_path):
    progress = Recording()
    bench = FakeBench()
    bench.settle_s = 0.01  # waited after every move
    outcome = run_procedure(
        Analysing(n_points=2, frames=3), bench, tmp_path / "run", progress=progress
    )
    assert outcome.status == "success"
    by_step: dict[int | None, list[str]] = {}
    for step, text in progress.actions:
        by_step.setdefault(step, []).append(text)
    # locate (a move, one frame), dark (no move, shutter shut), two scan points
    assert by_step[1] == ["moving", "settling", "waiting for the collimator", "exposing 1 frame"]
    assert by_step[2] == ["exposing 3 frames"]
    assert by_step[3] == by_step[4] == [
        "moving", "settling", "waiting for the collimator", "exposing 3 frames"
    ]  # fmt: skip
    assert by_step[None] == ["analysing", "analysing: fitting the curve"]


def test_report_action_outside_a_run_does_nothing_and_the_hook_is_scoped():
    seen: list[str] = []
    report_action("nobody listens")
    with reporting_actions(seen.append):
        report_action("inside")
        with reporting_actions(lambda text: seen.append(f"nested {text}")):
            report_action("deeper")
        report_action("inside again")
    report_action("after")
    assert seen == ["inside", "nested deeper", "inside again"]
