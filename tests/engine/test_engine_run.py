"""In-process engine behaviour: success, device errors, analysis errors, resume rules, dry run."""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from procedures.engine import analyze_run, plan_report, run_procedure
from station.errors import AnalysisError, ConfigError, DeviceTimeout, RunFileError
from station.runfile import Run

from .conftest import assert_same_run
from .fakes import FakeBench
from .procs import BrokenAnalysis, OtherScan, ScanProcedure


def test_success_stores_every_step_with_readback_and_results(tmp_path):
    bench = FakeBench()
    proc = ScanProcedure(n_points=4, frames=2)
    outcome = run_procedure(
        proc,
        bench,
        tmp_path / "run",
        header={"operator": "ada"},
        config_text="[bench]\nmount = 'detector'\n",
    )
    assert outcome.status == "success" and outcome.n_steps == 6
    run = Run.open(tmp_path / "run")
    assert run.status() == "success"
    assert run.header["operator"] == "ada"
    assert run.header["bench"] == bench.describe()
    assert len(run.header["config_sha256"]) == 64
    assert run.config_text().startswith("[bench]")
    assert {"python", "numpy", "station"} <= set(run.header["software"])
    assert bench.steps_begun == [1, 2, 3, 4, 5, 6]
    assert bench.state.data["shutter_open"] is False  # safe state after the run
    scan = run.step(4)
    assert scan.frames.shape == (2, 12, 12) and scan.frames.dtype == np.uint16
    assert scan.pose_commanded == {"X": -0.05, "Y": 0.0}
    assert scan.pose_readback["X"] == -0.05
    assert scan.collimator["shutter_open"] is True and scan.collimator["intensity"] == 0.8
    assert scan.exposure_ms == 20.0
    assert scan.t_end_s >= scan.t_start_s
    assert run.step(2).collimator["shutter_open"] is False  # the dark
    # the plan adapted: the window is centred on the spot found in the full frame
    assert run.step(1).roi.width == 40 and scan.roi.width == 12
    results = run.read_results()["fake-scan"]
    assert results["n_scan"] == 4
    assert results["slope_px_per_mm"] == pytest.approx(10.0, rel=0.05)
    assert run.load_array("centroids")["centroids_px"].shape == (4, 2)
    assert (tmp_path / "run" / "devices" / "fake.log").exists()


def test_signal_handlers_restored_after_run(tmp_path):
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    run_procedure(ScanProcedure(n_points=1), FakeBench(), tmp_path / "run")
    assert {sig: signal.getsignal(sig) for sig in before} == before


def test_device_timeout_mid_run_fails_naming_device_and_keeps_data(tmp_path):
    bench = FakeBench()
    bench.camera.fail_at_step[4] = DeviceTimeout("camera", "no frame within 2.0 s")
    outcome = run_procedure(ScanProcedure(n_points=5), bench, tmp_path / "run")
    assert outcome.status == "failed"
    assert outcome.device == "camera"
    assert "no frame within" in outcome.message
    run = Run.open(tmp_path / "run")
    assert run.status() == "failed"
    stop = run.last_stop()
    assert stop["device"] == "camera"
    errors = [e for e in run.events() if e["event"] == "error"]
    assert "DeviceTimeout" in errors[0]["traceback"]
    assert bench.state.data["safe_state_calls"] == 1
    assert bench.state.data["shutter_open"] is False and bench.state.data["moving"] is False
    assert run.n_steps == 3
    assert [r.index for r in run.steps()] == [1, 2, 3]
    assert "fake-scan" not in run.read_results()  # no analysis of a failed run


def test_failed_run_resumes_to_an_uninterrupted_equal(tmp_path):
    reference_dir = tmp_path / "reference"
    run_procedure(ScanProcedure(n_points=5), FakeBench(), reference_dir)
    bench = FakeBench()
    bench.stage.fail_at_step[4] = DeviceTimeout("stage", "not on target after 5 s")
    failed = run_procedure(ScanProcedure(n_points=5), bench, tmp_path / "run")
    assert failed.status == "failed" and failed.device == "stage" and failed.n_steps == 3
    resumed = run_procedure(ScanProcedure(n_points=5), FakeBench(), tmp_path / "run", resume=True)
    assert resumed.status == "success"
    assert_same_run(Run.open(tmp_path / "run"), Run.open(reference_dir))


def test_resume_refusals(tmp_path):
    run_dir = tmp_path / "run"
    run_procedure(ScanProcedure(n_points=2), FakeBench(), run_dir)
    with pytest.raises(RunFileError, match="already holds a run"):
        run_procedure(ScanProcedure(n_points=2), FakeBench(), run_dir)
    with pytest.raises(RunFileError, match="finished with success"):
        run_procedure(ScanProcedure(n_points=2), FakeBench(), run_dir, resume=True)

    bench = FakeBench()
    bench.camera.fail_at_step[2] = DeviceTimeout("camera", "timeout")
    failed_dir = tmp_path / "failed"
    run_procedure(ScanProcedure(n_points=2), bench, failed_dir, config_text="a = 1\n")
    with pytest.raises(RunFileError, match="params"):
        run_procedure(ScanProcedure(n_points=3), FakeBench(), failed_dir, resume=True)
    with pytest.raises(RunFileError, match="fake-broken-analysis"):
        run_procedure(BrokenAnalysis(n_points=2), FakeBench(), failed_dir, resume=True)
    with pytest.raises(RunFileError, match="another config"):
        run_procedure(
            ScanProcedure(n_points=2), FakeBench(), failed_dir, resume=True, config_text="a = 2\n"
        )
    with Run.open(failed_dir).writer_lock():  # another writer holds the run
        with pytest.raises(RunFileError, match="another process"):
            run_procedure(ScanProcedure(n_points=2), FakeBench(), failed_dir, resume=True)
    with pytest.raises(RunFileError, match="not a run directory"):
        run_procedure(ScanProcedure(n_points=2), FakeBench(), tmp_path / "none", resume=True)


def test_resume_detects_a_changed_plan(tmp_path):
    bench = FakeBench()
    bench.camera.fail_at_step[3] = DeviceTimeout("camera", "timeout")
    run_procedure(ScanProcedure(n_points=3), bench, tmp_path / "run")
    bench = FakeBench()
    outcome = run_procedure(OtherScan(n_points=3), bench, tmp_path / "run", resume=True)
    assert outcome.status == "failed"
    assert "plan" in outcome.message and "changed" in outcome.message
    assert bench.steps_begun == []  # nothing was acquired
    assert bench.state.data["safe_state_calls"] == 1


def test_analysis_failure_is_recorded_and_raw_data_stay(tmp_path):
    run_dir = tmp_path / "run"
    outcome = run_procedure(BrokenAnalysis(n_points=2), FakeBench(), run_dir)
    assert outcome.status == "success"
    assert "deliberately broken" in outcome.analysis_error
    run = Run.open(run_dir)
    section = run.read_results()["fake-broken-analysis"]
    assert section["error"]["type"] == "AnalysisError"
    analysis = [e for e in run.events() if e["event"] == "analysis"]
    assert analysis[-1]["ok"] is False
    assert run.n_steps == 4
    with pytest.raises(AnalysisError, match="deliberately broken"):
        analyze_run(run_dir, BrokenAnalysis)


def test_analyze_run_rebuilds_params_from_the_header(tmp_path):
    run_dir = tmp_path / "run"
    run_procedure(ScanProcedure(n_points=3, frames=2), FakeBench(), run_dir)
    results_file = run_dir / "results.json"
    first = json.loads(results_file.read_text())
    results_file.unlink()
    section = analyze_run(run_dir, ScanProcedure)
    assert section["n_scan"] == 3
    assert json.loads(results_file.read_text()) == first
    with pytest.raises(RunFileError, match="fake-scan"):
        analyze_run(run_dir, BrokenAnalysis)


def test_dry_run_counts_frames_sums_duration_and_reports_limits(tmp_path):
    bench = FakeBench()
    proc = ScanProcedure(n_points=5, frames=4, spacing_mm=0.5, x_start_mm=-0.5)
    outcome = run_procedure(proc, bench, tmp_path / "run", dry_run=True)
    report = outcome.dry_run
    assert outcome.status == "dry-run"
    assert report.n_steps == 7
    assert report.n_frames == 1 + 4 + 5 * 4
    # locate: move + 1 frame; dark: no move; 5 scan moves with 4 frames each
    assert report.estimated_s == pytest.approx((0.5 + 0.1) + 0.4 + 5 * (0.5 + 0.4))
    # x = -0.5, 0, 0.5, 1.0, 1.5 mm: the last one is outside +-1 mm
    assert len(report.problems) == 1
    assert "step 7 (scan 4)" in report.problems[0] and "X = 1.5" in report.problems[0]
    assert not (tmp_path / "run").exists()
    assert bench.state.data["moves"] == 0 and bench.state.data["grabs"] == 0
    assert bench.steps_begun == []
    assert plan_report(proc, bench) == report


def test_live_run_refuses_a_plan_outside_limits_before_moving(tmp_path):
    bench = FakeBench()
    proc = ScanProcedure(n_points=5, spacing_mm=0.5, x_start_mm=-0.5)
    with pytest.raises(ConfigError, match="X = 1.5"):
        run_procedure(proc, bench, tmp_path / "run")
    assert bench.state.data["moves"] == 0
    assert not (tmp_path / "run").exists()
