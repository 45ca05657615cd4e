"""The checksum index, `station verify`, `station runs --verify`, earlier results kept by a
re-analysis, and the exports' hashes (docs/run-format.md, "Checksums and verify")."""

from __future__ import annotations

import json
import re
import shutil

import h5py
import pytest
from astropy.io import fits
from click.testing import CliRunner

from procedures.registry import BUILT_IN
from station.app.cli import main
from station.errors import RunFileError
from station.files import INDEX_FILE, atomic_write_text
from station.integrity import Index, verify_run
from station.report import write_report
from station.runfile import Run, create_index, list_runs

from .conftest import copy_run

WRITTEN = r"\(written \d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ\)"


def station(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _recorded(run_dir) -> set[str]:
    index = Index(run_dir).refresh()
    return {rel for rel, record in index.latest.items() if not record.removed}


def test_every_file_of_a_finished_run_is_recorded_and_verifies(runs):
    for run_dir in runs.values():
        on_disk = {
            p.relative_to(run_dir).as_posix()
            for p in run_dir.rglob("*")
            if p.is_file() and not p.name.startswith(".") and p.name != INDEX_FILE
        }
        assert on_disk == _recorded(run_dir), run_dir
        result = station("verify", run_dir)
        assert result.exit_code == 0, result.output
        assert result.output.strip() == f"{run_dir}: OK ({len(on_disk) + 1} files)"
    reference = runs["reference-psf"]
    assert {"run.json", "config.toml", "events.jsonl", "results.json"} <= _recorded(reference)
    assert "report/index.html" in _recorded(reference)  # the report's files too
    assert "calibration.json" in _recorded(runs["distortion"])


def test_verify_names_each_damaged_file_and_says_what_is_wrong(runs, tmp_path):
    run_dir = copy_run(runs["reference-psf"], tmp_path)
    step = run_dir / "steps" / "000003.npz"
    data = bytearray(step.read_bytes())
    data[len(data) // 2] ^= 0x10
    step.write_bytes(bytes(data))
    (run_dir / "steps" / "000005.npz").unlink()
    results = run_dir / "results" / "reference_epsf.npz"
    results.write_bytes(results.read_bytes()[:100])
    result = station("verify", run_dir)
    assert result.exit_code == 1
    lines = result.output.splitlines()
    assert lines[0].startswith(f"{run_dir}: 3 problem(s) in ")
    assert re.search(rf"^  steps/000003\.npz: SHA-256 mismatch {WRITTEN}$", result.output, re.M)
    assert re.search(rf"^  steps/000005\.npz: missing {WRITTEN}$", result.output, re.M)
    assert re.search(
        r"^  results/reference_epsf\.npz: truncated: 100 of \d+ bytes", result.output, re.M
    )


def test_growing_files_may_grow_but_not_change(runs, tmp_path):
    run_dir = copy_run(runs["reference-psf"], tmp_path)
    with open(run_dir / "events.jsonl", "a") as log:
        log.write('{"event": "note", "t_utc": "2026-01-01T00:00:00Z"}\n')  # appended: fine
    with open(run_dir / "devices" / "stage.log", "a") as log:
        log.write("> POS?\n")
    assert station("verify", run_dir).exit_code == 0
    with open(run_dir / "events.jsonl", "a") as log:
        log.write("not json\n")  # a malformed line after the recorded ones
    result = station("verify", run_dir)
    assert result.exit_code == 1
    assert re.search(r"events\.jsonl: line \d+ is not well-formed JSON", result.output)


def test_an_index_line_cut_or_lost_is_flagged(runs, tmp_path):
    run_dir = copy_run(runs["reference-psf"], tmp_path)
    index = run_dir / INDEX_FILE
    lines = index.read_text().splitlines(keepends=True)
    step_lines = [k for k, line in enumerate(lines) if '"steps/000007.npz"' in line]
    del lines[step_lines[0]]  # the record of step 7 lost
    lines.insert(3, "{not a record\n")
    index.write_text("".join(lines))
    result = station("verify", run_dir)
    assert result.exit_code == 1
    assert f"  {INDEX_FILE}: line 4 is not a well-formed record" in result.output
    assert "  steps/000007.npz: not in checksums.jsonl" in result.output


def test_a_run_written_before_the_index_is_not_indexed_and_still_read_safely(runs, tmp_path):
    run_dir = copy_run(runs["reference-psf"], tmp_path)
    (run_dir / INDEX_FILE).unlink()
    result = station("verify", run_dir)
    assert result.exit_code == 0, result.output
    assert "not indexed" in result.output and "OK" not in result.output
    listing = station("runs", tmp_path, "--verify")
    assert listing.exit_code == 0 and "not indexed" in listing.output
    step = run_dir / "steps" / "000004.npz"
    step.write_bytes(step.read_bytes()[:500])  # no hash to compare: the reader still names it
    result = station("export", run_dir, "--format", "hdf5", "--out", tmp_path / "x.h5")
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "steps/000004.npz: unreadable as a step file" in result.output
    assert "BadZipFile" in result.output


def test_runs_names_folders_and_verifies(runs, tmp_path):
    original = runs["reference-psf"]
    for name in ("copy-a", "copy-b", "no-config", "no-header"):
        shutil.copytree(original, tmp_path / name)
    (tmp_path / "no-config" / "config.toml").unlink()
    (tmp_path / "no-header" / "run.json").unlink()
    step = tmp_path / "copy-b" / "steps" / "000002.npz"
    step.write_bytes(b"")
    result = CliRunner().invoke(main, ["runs", str(tmp_path), "--verify"], terminal_width=250)
    assert result.exit_code == 0, result.output
    rows = {line.split("│")[1].strip(): line for line in result.output.splitlines() if "│" in line}
    assert {"copy-a", "copy-b", "no-config", "no-header"} <= set(rows)
    run_id = json.loads((original / "run.json").read_text())["run_id"]
    assert f"│ {run_id} " in rows["copy-a"] and f"│ {run_id} " in rows["copy-b"]
    assert "OK (" in rows["copy-a"]
    assert "BROKEN (1): steps/000002.npz" in rows["copy-b"]
    assert "config.toml is missing" in result.output
    assert "run.json is missing" in result.output


def test_a_failed_reanalysis_keeps_the_results_and_records_the_failure(runs, tmp_path):
    run_dir = copy_run(runs["reference-psf"], tmp_path)
    kept = {
        rel: (run_dir / rel).read_bytes()
        for rel in ("results.json", "results/reference_epsf.npz", "report/index.html")
    }
    step = run_dir / "steps" / "000003.npz"
    step.write_bytes(step.read_bytes()[:-40])
    result = station("analyze", run_dir)
    assert result.exit_code == 1
    assert "steps/000003.npz: truncated" in result.output and "station verify" in result.output
    assert all((run_dir / rel).read_bytes() == data for rel, data in kept.items())
    (failure,) = (run_dir / "results").glob("failed-*.json")
    record = json.loads(failure.read_text())
    assert record["procedure"] == "reference-psf"
    assert "000003.npz" in record["error"]["message"] and record["error"]["traceback"]
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert events[-1]["event"] == "analysis" and events[-1]["ok"] is False
    assert "Traceback" in events[-1]["traceback"]
    report = verify_run(run_dir)[0]
    assert [rel for rel, _ in report.problems] == ["steps/000003.npz"]  # the record is indexed


def test_a_successful_reanalysis_keeps_the_replaced_results_numbered(runs, tmp_path):
    run_dir = copy_run(runs["reference-psf"], tmp_path)
    first = (run_dir / "results.json").read_bytes()
    arrays = (run_dir / "results" / "reference_epsf.npz").read_bytes()
    for number in ("001", "002"):
        result = station("analyze", run_dir, "--no-report")
        assert result.exit_code == 0, result.output
        previous = run_dir / "results" / "previous" / number
        assert (previous / "results.json").is_file()
        assert (previous / "results" / "reference_epsf.npz").is_file()
    assert (run_dir / "results" / "previous" / "001" / "results.json").read_bytes() == first
    kept = run_dir / "results" / "previous" / "001" / "results" / "reference_epsf.npz"
    assert kept.read_bytes() == arrays
    assert json.loads((run_dir / "results.json").read_bytes()) == json.loads(first)
    result = station("verify", run_dir)
    assert result.exit_code == 0, result.output


def test_a_distortion_reanalysis_keeps_its_calibration(runs, tmp_path):
    run_dir = copy_run(runs["distortion"], tmp_path)
    calibration = (run_dir / "calibration.json").read_bytes()
    config = run_dir / "config.toml"
    config.write_bytes(config.read_bytes()[:-3])
    assert station("analyze", run_dir, "--no-report").exit_code == 1
    assert (run_dir / "calibration.json").read_bytes() == calibration
    config.write_bytes((runs["distortion"] / "config.toml").read_bytes())
    result = station("analyze", run_dir, "--no-report")
    assert result.exit_code == 0, result.output
    previous = run_dir / "results" / "previous" / "001"
    assert (previous / "results.json").is_file()
    assert station("verify", run_dir).exit_code == 0


def test_report_refuses_a_run_whose_header_is_invalid_and_writes_nothing(runs, tmp_path):
    run_dir = copy_run(runs["reference-psf"], tmp_path)
    shutil.rmtree(run_dir / "report")
    (run_dir / INDEX_FILE).unlink()  # with the index, the hash names it first (test_faults)
    (run_dir / "run.json").write_text('{"format": "star-calibration-station/run", "params": ')
    result = station("report", run_dir)
    assert result.exit_code == 1
    assert "run.json: not valid JSON" in result.output
    assert not (run_dir / "report").exists()
    with pytest.raises(RunFileError, match="run.json: unreadable .*no report written"):
        write_report(run_dir, procedures=BUILT_IN, renders=False)
    assert not (run_dir / "report").exists()


def test_exports_carry_the_hashes_and_verify(exports, tmp_path):
    with h5py.File(exports["hdf5"], "r") as f:
        assert len(f["/run.json"].attrs["sha256"]) == 64
        assert len(f["/steps/000001/frames"].attrs["sha256"]) == 64
        assert INDEX_FILE in f and f.attrs["index_lines"] > 0
    with fits.open(exports["fits"]) as hdus:
        assert len(hdus[0].header["RUN_SHA256"]) == 64
        assert len(hdus[1].header["SHA256"]) == 64
    for path in exports.values():
        assert path.with_name(path.name + ".sha256").is_file()
    result = station("verify", exports["hdf5"], exports["fits"])
    assert result.exit_code == 0, result.output
    assert result.output.count(": OK (") == 2
    # an altered dataset inside the file is named even without the sidecar
    copy = tmp_path / "ref.h5"
    copy.write_bytes(exports["hdf5"].read_bytes())
    with h5py.File(copy, "r+") as f:
        f["/steps/000002/frames"][0, 0, 0] += 1
    result = station("verify", copy)
    assert result.exit_code == 1 and "/steps/000002/frames: SHA-256 mismatch" in result.output


def test_a_full_run_parent_is_verified_with_its_sub_runs(runs, tmp_path):
    parent = tmp_path / "full"
    parent.mkdir()
    create_index(parent)  # as `run_full` does: full.json and the parent's report are recorded
    atomic_write_text(parent / "full.json", '{"procedures": ["reference-psf"]}\n')
    copy_run(runs["reference-psf"], parent)
    result = station("verify", parent)
    assert result.exit_code == 0, result.output
    n_sub = len(_recorded(runs["reference-psf"])) + 1
    assert result.output.splitlines() == [
        f"{parent}: OK (2 files)",
        f"{parent / runs['reference-psf'].name}: OK ({n_sub} files)",
    ]
    assert [info.folder for info in list_runs(tmp_path)] == []  # the parent is not a run
    (parent / "full.json").write_text("{}")
    result = station("verify", parent)
    assert result.exit_code == 1 and "  full.json: truncated: 2 of " in result.output


def test_logs_of_a_run_that_crashed_before_closing_them_are_not_broken(tmp_path):
    run = Run.create(tmp_path / "crashed", {"run_id": "c", "procedure": {"name": "x"}}, "a = 1\n")
    log = run.open_event_log()
    log.append("start", pid=1)  # the writer is killed: the log is never closed
    (run.devices_dir / "stage.log").write_text("> MOV X 1\n")
    (report,) = verify_run(run.path)
    assert report.ok and report.n_files == 3  # config.toml, run.json, the index
    assert any("events.jsonl: not recorded yet" in note for note in report.notes)
    log.close()  # closing records it: from now on it is checked
    (run.path / "events.jsonl").write_text("")
    (report,) = verify_run(run.path)
    assert [rel for rel, _ in report.problems] == ["events.jsonl"]
