"""A run stopped by SIGTERM from outside, listed as aborted, then resumed to success."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from .conftest import CAO, runs_row, station, station_process, stop_process


def _checkpoints(run_dir) -> int:
    events = run_dir / "events.jsonl"
    if not events.exists():
        return 0
    return sum('"event": "checkpoint"' in line for line in events.read_text().splitlines())


@pytest.fixture
def out_dir(tmp_path):
    return tmp_path / "runs"


def test_sigterm_aborts_the_run_and_resume_finishes_it(reference_run, out_dir):
    _, reference = reference_run
    run_dir = out_dir / "sc"
    # 11 x 6 grid-scan positions + locate + dark = 68 steps (external reference, cog only: quick)
    args = [
        "run", "scurve", "--config", CAO, "--out", out_dir, "--name", "sc",
        "--reference", reference, "-p", "scan=grid", "-p", "frames_per_position=2",
        "-p", "step_px=0.2", "-p", "algorithms=cog", "--progress", "plain", "--no-report",
    ]  # fmt: skip
    proc = station_process(*args)
    try:
        deadline = time.monotonic() + 60
        while _checkpoints(run_dir) < 1:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint within 60 s"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        stop_process(proc)
    assert proc.returncode == 1, err.decode()
    assert "ended aborted: stopped by SIGTERM" in err.decode()
    assert "run directory" not in out.decode()
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)

    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    stop = [e for e in events if e["event"] == "stop"]
    assert [e["status"] for e in stop] == ["aborted"]
    assert any(e["event"] == "safe_state" and e["ok"] for e in events)
    stored = _checkpoints(run_dir)
    assert 1 <= stored < 68

    listing = station("runs", out_dir)
    assert listing.exit_code == 0
    assert runs_row(listing.output, "sc")[2:5] == ["scurve", "aborted", str(stored)]

    # a resumed run keeps its params and its config
    result = station("run", "scurve", "--resume", run_dir, "-p", "frames_per_position=3")
    assert result.exit_code == 2 and "stored parameters" in result.stderr
    other = out_dir / "other.toml"
    other.write_text(CAO.read_text().replace("seed = 2019", "seed = 7"))
    result = station("run", "scurve", "--resume", run_dir, "--config", other)
    assert result.exit_code == 1 and "another config" in result.stderr
    assert _checkpoints(run_dir) == stored

    result = station("run", "scurve", "--resume", run_dir, "--config", CAO,
                     "--progress", "quiet", "--no-report")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert f"run directory: {run_dir}" in result.output
    assert runs_row(station("runs", out_dir).output, "sc")[2:5] == ["scurve", "success", "68"]
    results = json.loads((run_dir / "results.json").read_text())["scurve"]
    assert "error" not in results and "cog" in results["algorithms"]
