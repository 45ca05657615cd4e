"""One reduced end-to-end run per procedure on the simulated bench, through the real channels
(GCS stage on a pseudo-terminal, Modbus collimator on 127.0.0.1), scored against the truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from procedures.distortion import Distortion
from station.app.presets import preset
from station.app.runner import run_full
from station.compare import compare_calibrations
from station.config import load_config
from station.runfile import Run

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"

READ = Distortion.calibration_figures  # the reader of calibration.json


def _results(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())


@pytest.fixture(scope="module")
def cao_config():
    return load_config(CONFIGS / "sim-cao2019.toml")


@pytest.fixture(scope="module")
def reference_run(sim_run):
    return sim_run("sim-cao2019", "reference-psf", frames_per_position=4)


def test_reference_psf_run_holds_raw_data_and_the_reference(reference_run):
    run = Run.open(reference_run)
    assert run.status() == "success"
    assert run.n_steps == 18  # locate + dark + 16 grid positions
    section = _results(reference_run)["reference-psf"]
    assert "error" not in section, section
    assert section["oversampling"] == 4
    arrays = run.load_array("reference_epsf")
    assert arrays["samples"].shape == (28, 28)
    # the simulated spot sits on a pixel centre at the stage origin: the reference centroid
    # (relative to the window centre) is within the stage accuracy of zero
    assert np.hypot(*section["centroid_px"]) < 0.05
    truth = section["truth"]
    assert truth["estimated_offset_error_rms_px"] < 0.02
    assert (reference_run / "devices" / "stage.log").stat().st_size > 0


def test_scurve_with_external_reference_ranks_algorithms(sim_run, reference_run):
    run_dir = sim_run(
        "sim-cao2019",
        "scurve",
        scan="grid",
        frames_per_position=4,
        step_px=0.2,
        span_x_px=1.0,
        span_y_px=0.6,
        algorithms="cog,cog_threshold,gauss,resampling",
        **{"reference.run": reference_run},
    )
    section = _results(run_dir)["scurve"]
    assert "error" not in section, section
    algorithms = section["algorithms"]
    for name in ("cog", "cog_threshold", "gauss", "resampling"):
        for key in ("rms_x_px", "rms_y_px", "pv_x_px", "pv_y_px", "random_x_px", "random_y_px"):
            assert np.isfinite(algorithms[name][key])
    truth = section["truth"]
    # plain CoG in a 5 x 5 window with background is far worse than the model fits
    assert truth["resampling"]["rms_x_px"] < truth["cog"]["rms_x_px"] / 3
    # scoring against commanded moves agrees with the truth to the stage accuracy
    assert abs(algorithms["cog"]["rms_x_px"] - truth["cog"]["rms_x_px"]) < 0.01


def test_distortion_run_calibrates_focal_length_and_principal_point(tmp_path, sim_run):
    run_dir = sim_run("sim-he2011", "distortion", "grid7")
    section = _results(run_dir)["distortion"]
    assert "error" not in section, section
    truth = section["truth"]
    assert abs(truth["focal_error_um"]) < 5.0
    assert abs(truth["classic_focal_error_um"]) > 20.0  # the classic method is biased
    assert np.all(np.abs(truth["principal_point_error_px"]) < 2.0)
    assert section["angular_distance_calibrated_rad"] < section["angular_distance_classic_rad"] / 5
    j = section["angle_set_deviation"]
    assert j["calibrated"]["absolute"] < j["classic"]["absolute"] / 5
    quest_rms = section["quest_attitude_scatter_rad"]
    assert quest_rms["calibrated"] < quest_rms["classic"] / 3
    # the distortion map is eq. 8's displacement: several px at the corners of this sensor
    arrays = Run.open(run_dir).load_array("distortion")
    assert np.hypot(*arrays["displacement_px"].T).max() > 2.0
    calibration = json.loads((run_dir / "calibration.json").read_text())
    assert calibration["focal_mm"] == pytest.approx(section["focal_mm"])
    assert "principal_point_rotation_px" in section
    # `station compare`: a calibration against itself changed nothing; a focal length moved by
    # 5 combined u_c is flagged, and only that
    same = compare_calibrations(run_dir, run_dir / "calibration.json", READ)
    assert same["changed"] == [] and len(same["changes"]) >= 8
    assert same["uncertainty"]["a"] == "combined standard uncertainty u_c"
    moved = dict(
        calibration,
        focal_mm=calibration["focal_mm"] + 5 * 2**0.5 * section["focal_uncertainty_mm"],
    )
    (tmp_path / "later.json").write_text(json.dumps(moved))
    later = compare_calibrations(run_dir, tmp_path / "later.json", READ)
    assert later["changed"] == ["focal_length"]
    assert later["changes"][0]["change_over_sigma"] == pytest.approx(5.0)


def test_full_run_on_the_detector_mount_writes_one_report(tmp_path, cao_config):
    overrides = {
        "reference-psf": preset("reference-psf", "tiny"),
        "scurve": {
            "scan": "grid",
            "frames_per_position": 2,
            "step_px": 0.25,
            "span_x_px": 1.25,
            "span_y_px": 0.75,
            "algorithms": "cog,resampling",
            "dark_frames": 2,
        },
    }
    parent = run_full(cao_config, tmp_path, name="full", progress_mode="quiet", overrides=overrides)
    assert Run.open(parent / "01-reference-psf").status() == "success"
    assert Run.open(parent / "02-scurve").status() == "success"
    assert _results(parent / "02-scurve")["scurve"]["positions"] == 24
    html = (parent / "report" / "index.html").read_text()
    assert "modelled lab time" in html
    # the simulator clock runs faster than real time, and the modelled duration is recorded
    stop = [e for e in Run.open(parent / "02-scurve").events() if e["event"] == "stop"][-1]
    assert stop["bench_elapsed_s"] > stop["wall_elapsed_s"] > 0
