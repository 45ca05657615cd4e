"""Reduced end-to-end runs on the simulated bench: results.json and calibration.json carry the
uncertainty budget, with the operator-side specifications of the config propagated (type B)."""

from __future__ import annotations

import json

import pytest

from station.config import load_config_text
from station.runfile import Run

# the operator-side specifications, merged over the shipped config (`sim_run` config_edits)
SPECS = {
    "stage": {
        "accuracy_um": 0.06,
        "repeatability_urad": 1.0,
        "serial_number": "ST-7",
        "calibration_date": "2026-01-15",
    },
    "collimator": {
        "collimation_error_arcsec": 0.5,
        "intensity_stability": 0.002,
        "calibration_date": "2025-11-02",
    },
    "camera": {"serial_number": "CAM-42", "calibration_date": "2026-02-01"},
}


def _line(budget: dict, name: str) -> dict:
    return next(c for c in budget["contributions"] if c["name"] == name)


def test_distortion_results_and_calibration_carry_the_budget(sim_run):
    params = {
        "grid_n": 6,
        "frames_per_point": 2,
        "reference.frames_per_position": 2,
        "dark_frames": 2,
        "roll_steps": 0,
        "model": "brown",
        "algorithm": "resampling",
    }
    run_dir = sim_run("sim-he2011", "distortion", config_edits=SPECS, **params)
    section = json.loads((run_dir / "results.json").read_text())["distortion"]
    assert "error" not in section, section
    unc = section["uncertainty"]
    calibration = json.loads((run_dir / "calibration.json").read_text())
    assert calibration["uncertainty"] == unc
    budgets = unc["budgets"]
    for key in ("focal_mm", "principal_point_x_px", "principal_point_y_px"):
        assert key in budgets
    assert {"distortion_map_rms_px", "distortion_map_max_px", "coefficient_k1"} <= set(budgets)
    focal = budgets["focal_mm"]
    assert focal["value"] == pytest.approx(section["focal_mm"])
    assert focal["expanded_uncertainty"] == pytest.approx(
        2 * focal["combined_standard_uncertainty"]
    )
    # the stated 1 urad stage repeatability moves a star by f r / pitch = 7.8e-3 px; it enters
    # the focal length through the fit's sensitivity sigma_f / point_sigma
    c = section["focal_sigma_mm"] / section["point_sigma_px"]
    stage = _line(focal, "stage repeatability")
    assert stage["stated"] and stage["type"] == "B"
    assert stage["standard_uncertainty"] == pytest.approx(c * 51.5 / 6.58966 * 1e-3, rel=0.01)
    assert _line(focal, "collimation error")["standard_uncertainty"] > 0
    # the parts never explain less than the fit's own standard error
    assert focal["combined_standard_uncertainty"] >= section["focal_sigma_mm"] * (1 - 1e-9)
    # a uniform centroid shift moves the principal point one for one
    pp = _line(budgets["principal_point_x_px"], "reference ePSF registration x")
    assert pp["sensitivity"] == pytest.approx(1.0, abs=0.05)
    devices = {d["device"]: d for d in unc["equipment"]["devices"]}
    assert "C-887" in devices["stage"]["identity"]
    assert devices["stage"]["calibration_date"] == "2026-01-15"
    assert devices["camera"]["serial_number"] == "CAM-42"
    assert not any("calibration date" in w for w in unc["warnings"])
    # eq. 13 on hold-out points, beside the in-sample figure
    held = section["angular_distance_holdout_rad"]
    assert held["calibrated"] >= 0.5 * section["angular_distance_calibrated_rad"]
    assert held["calibrated"] < held["classic"]


def test_scurve_results_carry_the_budget(sim_run):
    params = {
        "scan": "grid",
        "frames_per_position": 3,
        "step_px": 0.25,
        "span_x_px": 1.0,
        "span_y_px": 0.5,
        "algorithms": "cog",
        "reference.steps_per_pixel": 2,
        "reference.frames_per_position": 2,
        "dark_frames": 2,
    }
    run_dir = sim_run("sim-cao2019", "scurve", config_edits=SPECS, **params)
    config = load_config_text(Run.open(run_dir).config_text())
    section = json.loads((run_dir / "results.json").read_text())["scurve"]
    assert "error" not in section, section
    stats = section["algorithms"]["cog"]
    budgets = section["uncertainty"]["algorithms"]["cog"]
    systematic = budgets["systematic_rms_x_px"]
    assert systematic["value"] == pytest.approx(stats["rms_x_px"])
    stage = _line(systematic, "stage accuracy")
    assert (
        stage["stated"] and 0 < stage["standard_uncertainty"] <= 0.06 / config.sensor.pixel_pitch_um
    )
    random = budgets["random_x_px"]
    assert _line(random, "intensity stability")["standard_uncertainty"] == pytest.approx(
        0.002 * stats["random_x_px"]
    )
    # 15 positions x 2 degrees of freedom: u(s) = s / sqrt(2 x 30)
    sampling = _line(random, "sampling of the scatter")
    assert sampling["standard_uncertainty"] == pytest.approx(stats["random_x_px"] / 60**0.5)
    assert random["effective_dof"] is not None and random["coverage_probability"] < 0.9545
