"""One reader of a run's status: `Run.status`, `station runs`, `station analyze` and the report
agree, also for a resumed-then-crashed run, a run copied from another host and a run directory
read while its writer is still at work."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from procedures.engine import analyze_run, run_procedure
from procedures.registry import BUILT_IN
from station.app.cli import main
from station.errors import RunFileError
from station.files import atomic_write_text
from station.report import write_report
from station.runfile import Run, list_runs, process_identity

from .fakes import FakeBench
from .procs import ScanProcedure


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def _rewrite_events(run_dir: Path, events: list[dict]) -> None:
    # rewritten on purpose, through the station's writer: recorded in checksums.jsonl
    atomic_write_text(run_dir / "events.jsonl", "".join(json.dumps(e) + "\n" for e in events))


def _report_status(run_dir: Path) -> tuple[str, str]:
    paths = write_report(run_dir, procedures=BUILT_IN, renders=False)
    entry = json.loads(paths.summary.read_text())["runs"][0]
    return entry["status"], entry["message"]


def _runs_listing(directory: Path) -> str:
    result = CliRunner().invoke(main, ["runs", str(directory)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture
def finished_run(tmp_path) -> Path:
    """A real engine run of the fake scan, finished with success."""
    run_dir = tmp_path / "runs" / "scan"
    outcome = run_procedure(ScanProcedure(n_points=3, frames=2), FakeBench(), run_dir)
    assert outcome.status == "success", outcome.message
    return run_dir


def test_aborted_then_resumed_then_crashed_reads_crashed_everywhere(finished_run):
    """The latest start decides: its missing stop record beats the earlier `aborted` one."""
    events = _events(finished_run)
    first_start = events[0]
    aborted = {**events[-1], "status": "aborted", "message": "stopped by SIGINT; resume to go on"}
    resumed = {**first_start, "resume": True, "first_step": 2, "pid": _dead_pid()}
    resumed["proc_start_ticks"] = None
    # start -> 1 step -> stop aborted; start (resume) -> 1 more step -> killed (no stop)
    _rewrite_events(
        finished_run,
        [first_start, events[1], events[2], aborted, resumed, events[3], events[4]],
    )
    run = Run.open(finished_run)
    assert run.status() == "crashed"
    assert run.last_stop() is None
    (info,) = list_runs(finished_run.parent)
    assert info.status == "crashed" and "pid" in info.message
    assert "CRASHED" in _runs_listing(finished_run.parent)
    status, message = _report_status(finished_run)
    assert status == "crashed"  # the report's old reader said "aborted" (last stop of the log)
    assert "no stop event" in message
    analyze_run(finished_run, ScanProcedure)  # a crashed run can be re-analysed


def test_run_copied_from_another_host_without_stop_reads_crashed(finished_run):
    events = _events(finished_run)
    assert events[-1]["event"] == "stop"
    start = events[0]
    # a run killed on the lab PC and copied here: its pid/boot id/ticks mean nothing on this
    # machine (they are even those of this live process, so a liveness check would say alive)
    foreign = {**start, **process_identity(), "host": "lab-pc-7", "boot_id": "0000-other-boot"}
    _rewrite_events(finished_run, [foreign, *events[1:-1]])
    run = Run.open(finished_run)
    state = run.state()
    assert state.status == "crashed" and state.host == "lab-pc-7"
    assert "lab-pc-7" in state.message
    assert "lab-pc-7" in _runs_listing(finished_run.parent)
    assert _report_status(finished_run)[0] == "crashed"
    results_file = finished_run / "results.json"
    before = json.loads(results_file.read_text())
    results_file.unlink()
    section = analyze_run(finished_run, ScanProcedure)  # `station analyze` accepts it
    assert section == before["fake-scan"]
    # the same host name with its stop record: the stop record wins as for any run
    _rewrite_events(finished_run, [foreign, *events[1:]])
    assert Run.open(finished_run).status() == "success"


def test_run_read_while_its_writer_is_at_work(finished_run):
    """A half-written event line and a step file being written: readers see the stored part."""
    events = _events(finished_run)
    live = {**events[0], **process_identity()}  # this test process is the "writer"
    steps = [e for e in events[1:] if e["event"] in ("step", "checkpoint")][:4]
    text = "".join(json.dumps(e) + "\n" for e in [live, *steps])
    # rewinding a finished run by hand: its checksum index would (rightly) call that damage
    (finished_run / "checksums.jsonl").unlink()
    (finished_run / "events.jsonl").write_text(text + '{"event": "step", "index": 3, "lab')
    for name in ("000003.npz",):  # step 3 not durable yet: only its temp file exists
        path = finished_run / "steps" / name
        partial = path.read_bytes()[:100]
        path.unlink()
        (finished_run / "steps" / f".{name}.tmp-{os.getpid()}").write_bytes(partial)
    run = Run.open(finished_run)
    assert run.status() == "running"
    assert [e["event"] for e in run.events()][-1] == "checkpoint"  # torn line skipped
    assert run.n_steps == 2 and [s.index for s in run.steps()] == [1, 2]
    assert np.asarray(run.step(2).frames).dtype == np.uint16
    (info,) = list_runs(finished_run.parent)
    assert (info.status, info.n_steps) == ("running", 2)
    with pytest.raises(RunFileError, match="still being written"):
        analyze_run(finished_run, ScanProcedure)
    paths = write_report(finished_run, procedures=BUILT_IN, renders=False)
    summary = json.loads(paths.summary.read_text())
    assert summary["runs"][0]["status"] == "running"
    assert summary["verdict"] == "INCOMPLETE"
    assert any("1 line(s) are not JSON" in p for p in summary["runs"][0]["problems"])
