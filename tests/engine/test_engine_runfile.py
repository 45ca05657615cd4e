"""Run directory layout, crash tolerance, status, listing and name sanitising."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from station.devices import Roi
from station.errors import RunFileError
from station.runfile import (
    Run,
    StepRecord,
    list_runs,
    new_run_id,
    process_identity,
    run_path,
    safe_run_name,
)

HEADER = {"run_id": "r", "procedure": {"name": "demo"}, "params": {}, "created_utc": "2025"}


def make_record(index: int, value: int = 7) -> StepRecord:
    return StepRecord(
        index=index,
        label=f"step {index}",
        meta={"k": index, "nested": [1, 2.5]},
        pose_commanded={"X": 0.1 * index},
        pose_readback={"X": 0.1 * index + 1e-6, "Y": 0.0},
        frames=np.full((2, 3, 4), value, dtype=np.uint16),
        timestamps_s=np.array([1.0, 1.5]),
        roi=Roi(5, 6, 4, 3),
        collimator={"ready": True, "intensity": 0.5},
        exposure_ms=12.5,
        t_start_s=1.0,
        t_end_s=2.0,
        request={"label": f"step {index}"},
    )


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def started(run: Run, **identity) -> None:
    with run.open_event_log() as log:
        log.append("start", **{**process_identity(), **identity})


def test_step_round_trip_and_layout(tmp_path):
    run = Run.create(tmp_path / "run", HEADER, "x = 1\n")
    for sub in ("steps", "devices", "results", "report"):
        assert (tmp_path / "run" / sub).is_dir()
    record = make_record(1)
    run.write_step(record)
    back = Run.open(tmp_path / "run").step(1)
    assert back.info() == record.info()
    # bit-exact: write/read round trip: exact
    assert back.frames.dtype == np.uint16 and np.array_equal(back.frames, record.frames)
    assert np.array_equal(back.timestamps_s, record.timestamps_s)
    assert back.mean_frame().dtype == np.float64
    assert not any(p.name.startswith(".") for p in (tmp_path / "run" / "steps").iterdir())
    with pytest.raises(RunFileError, match="step 2 is not stored"):
        run.step(2)


def test_n_steps_is_the_unbroken_prefix_and_resume_cleanup(tmp_path):
    run = Run.create(tmp_path / "run", HEADER)
    for index in (1, 2, 4):
        run.write_step(make_record(index))
    (run.steps_dir / ".000003.npz.tmp-123").write_bytes(b"partial")
    assert run.n_steps == 2
    assert [r.index for r in run.steps()] == [1, 2]
    removed = {p.name for p in run.discard_incomplete()}
    assert removed == {"000004.npz", ".000003.npz.tmp-123"}
    assert sorted(p.name for p in run.steps_dir.iterdir()) == ["000001.npz", "000002.npz"]


def test_truncated_event_line_is_skipped_and_appending_goes_on(tmp_path):
    run = Run.create(tmp_path / "run", HEADER)
    started(run)
    with open(run.events_path, "a") as f:
        f.write('{"event": "checkpoint", "ind')  # a crash mid-line
    with run.open_event_log() as log:
        log.append("stop", status="aborted", message="m", device=None)
    assert [e["event"] for e in run.events()] == ["start", "stop"]
    assert run.status() == "aborted"


def test_status_running_crashed_and_other_boot(tmp_path):
    run = Run.create(tmp_path / "a", HEADER)
    assert run.status() == "crashed"  # created, never started
    started(run)
    assert run.status() == "running"  # this very process
    run = Run.create(tmp_path / "b", HEADER)
    started(run, pid=dead_pid(), proc_start_ticks=None)
    assert run.status() == "crashed"
    run = Run.create(tmp_path / "c", HEADER)
    started(run, boot_id="another-boot")
    assert run.status() == "crashed"
    run = Run.create(tmp_path / "d", HEADER)
    started(run, proc_start_ticks=1)  # our pid, but a different process (pid reused)
    assert run.status() == "crashed"
    with run.open_event_log() as log:
        log.append("stop", status="failed", message="x", device="stage")
        log.append("start", **process_identity())
    assert run.status() == "running"  # a resume is under way


def test_results_and_arrays(tmp_path):
    run = Run.create(tmp_path / "run", HEADER)
    run.write_results("a", {"v": np.float64(1.5), "arr": np.arange(3)})
    run.write_results("b", {"w": (1, 2)})
    assert run.read_results() == {"a": {"v": 1.5, "arr": [0, 1, 2]}, "b": {"w": [1, 2]}}
    run.save_array("grid", x=np.arange(4.0), m=np.eye(2))
    arrays = run.load_array("grid")
    # bit-exact: .npz round trip: exact
    assert np.array_equal(arrays["m"], np.eye(2))
    with pytest.raises(RunFileError):
        run.save_array("../evil", x=np.zeros(1))
    with pytest.raises(RunFileError, match="dtype object"):
        run.save_array("obj", x=np.array([{}], dtype=object))
    with pytest.raises(RunFileError, match="station analyze"):
        run.load_array("missing")


def test_open_refuses_non_runs(tmp_path):
    with pytest.raises(RunFileError, match="not a run directory"):
        Run.open(tmp_path)
    (tmp_path / "run.json").write_text("{not json")
    with pytest.raises(RunFileError, match="not valid JSON"):
        Run.open(tmp_path)
    (tmp_path / "run.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(RunFileError, match="not a run header"):
        Run.open(tmp_path)


def test_list_runs(tmp_path):
    a = Run.create(tmp_path / "a", {**HEADER, "run_id": "a", "created_utc": "2025-01-01"})
    started(a)
    with a.open_event_log() as log:
        log.append("stop", status="success", message="ok", device=None)
    a.write_step(make_record(1))
    b = Run.create(tmp_path / "b", {**HEADER, "run_id": "b", "created_utc": "2025-01-02"})
    started(b, pid=dead_pid(), proc_start_ticks=None)
    (tmp_path / "not-a-run").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "run.json").write_text("{")
    infos = {info.run_id: info for info in list_runs(tmp_path)}
    assert set(infos) == {"a", "b", "broken"}
    assert (infos["a"].status, infos["a"].n_steps, infos["a"].procedure) == ("success", 1, "demo")
    assert infos["b"].crashed and not infos["a"].crashed
    assert infos["broken"].status == "invalid"


@pytest.mark.parametrize(
    "name, expected",
    [
        ("../x", "x"),
        ("/etc/passwd", "etc-passwd"),
        ("a/b", "a-b"),
        ("..hidden", "hidden"),
        ("ok_name-1.2", "ok_name-1.2"),
        ("C:\\tmp\\x", "C-tmp-x"),
    ],
)
def test_safe_run_name(name, expected):
    assert safe_run_name(name) == expected


def test_run_path_stays_inside(tmp_path):
    for name in ("..", "../..", "/", "../../etc", "a/../../b"):
        try:
            path = run_path(tmp_path, name)
        except RunFileError:
            continue
        assert path.parent == tmp_path.resolve()
    with pytest.raises(RunFileError):
        safe_run_name("../..")
    run_id = new_run_id("reference-psf")
    assert run_id == safe_run_name(run_id) and "reference-psf" in run_id
    assert os.sep not in run_id
