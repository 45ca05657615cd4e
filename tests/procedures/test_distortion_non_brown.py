"""Targets of issue 11 on the lens benches outside the Brown model (configs/sim-lens-*.toml), on
reduced runs (the `sim_run` preset ``grid7`` without its roll circles: 7 x 7 points, 3 frames;
fixed seeds, the configs' `[sim] seed`):
hold-out RMS, focal length within 3 stated sigma (the budget's u_c), and the principal point
either reported as not identified or, with a mounting prior of 5 arcsec on the true mounting,
within 3 stated sigma of the axis point. The test plays the theodolite: it reads the true
mounting from `[sim.geometry]` and passes it as ``-p mounting_prior``; the analysis itself never
reads `[sim.*]`. Full-size figures: bench/distortion_chain.py (docs/results.md)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from procedures.distortion import Distortion
from procedures.engine import analyze_run
from station.config import load_config
from station.configs import shipped_config
from station.runfile import Run

# 2.2 min CPU in all (measured on a loaded machine: 131 s user); the
# timeout (wall) leaves room for a loaded one
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

PRIOR_ARCSEC = 5.0
# Hold-out RMS target (issue 11). The map bench's local bump (sigma 0.2 of the half width, 0.5 px)
# falls between the 7 x 7 points (360 px apart) and cannot be predicted there; at full size
# (21 x 21) brown+spline meets the target (0.013 px; docs/results.md,
# tests/analysis/test_residual_correction.py).
HOLDOUT_MAX_PX = {"lens-ftheta": 0.02, "lens-radial": 0.02, "lens-decentred": 0.02}
MAP_REDUCED_HOLDOUT_MAX_PX = 0.1


def _prior_text(config) -> str:
    u, v, w = config.sim.geometry.mounting_misalignment_deg
    return f"{u},{v},{w};{PRIOR_ARCSEC}"


def _results(run_dir: Path) -> tuple[dict, dict]:
    section = json.loads((run_dir / "results.json").read_text())["distortion"]
    assert "error" not in section, section
    return section, json.loads((run_dir / "calibration.json").read_text())


def _run(sim_run, bench: str, prior: bool) -> Path:
    """The shared reduced run of sim-`bench` (read only), with the mounting prior or without."""
    config = load_config(shipped_config(f"sim-{bench}"))
    stated = _prior_text(config) if prior else ""
    return sim_run(f"sim-{bench}", "distortion", "grid7", roll_steps=0, mounting_prior=stated)


@pytest.fixture(scope="module")
def ftheta(sim_run, tmp_path_factory):
    """sim-lens-ftheta without a prior, then a copy of the same data reanalysed with the prior."""
    run_dir = _run(sim_run, "lens-ftheta", prior=False)
    free = _results(run_dir)
    copy = tmp_path_factory.mktemp("ftheta") / "run"
    shutil.copytree(run_dir, copy)
    run = Run.open(copy)
    values = {key: entry["value"] for key, entry in run.params.items()}
    values["mounting_prior"] = _prior_text(load_config(shipped_config("sim-lens-ftheta")))
    analyze_run(copy, Distortion(**values))
    return free, _results(copy)


def _check_prior_targets(section: dict, calibration: dict, holdout_max_px: float) -> None:
    truth = section["truth"]
    assert section["holdout_rms_px"] <= holdout_max_px
    assert abs(truth["focal_error_uncertainties"]) <= 3.0
    assert section["principal_point_identified"] is True
    assert section["mounting_prior"]["sigma_arcsec"] == PRIOR_ARCSEC
    # against the axis point (docs/results.md, "Truth of a non-Brown lens")
    assert np.all(np.abs(truth["principal_point_error_uncertainties"]) <= 3.0)
    # a 5 arcsec prior is 0.19 px at 51.5 mm / 6.59 um: the stated sigma is of that order
    assert max(section["principal_point_uncertainty_px"]) < 1.0
    assert section["direction_map"]["frame"] == "sensor"
    assert list(calibration)[:2] == ["direction_map", "parameter_split"]
    assert calibration["parameter_split"]["principal_point_identified"] is True
    assert calibration["parameter_split"]["focal_gauge_dependent"] is False


def test_ftheta_without_prior_reports_the_principal_point_not_identified(ftheta):
    (section, calibration), _ = ftheta
    truth = section["truth"]
    assert section["holdout_rms_px"] <= HOLDOUT_MAX_PX["lens-ftheta"]
    assert abs(truth["focal_error_uncertainties"]) <= 3.0
    # the gauge-dependent principal point is tens of px off and flagged, not stated to 0.4 px
    assert np.max(np.abs(truth["principal_point_error_px"])) > 5.0
    assert section["principal_point_identified"] is False
    assert "alignment cube" in section["principal_point_identification"]
    assert section["identifiability"]["pp_misalignment_max_abs_correlation"] > 0.99
    assert section["direction_map"]["frame"] == "platform"
    split = calibration["parameter_split"]
    assert split["principal_point_identified"] is False
    # the focal length is flagged gauge-dependent with it; the gauge-free products are named
    assert section["focal_gauge_dependent"] is True and split["focal_gauge_dependent"] is True
    assert "gauge-dependent" in split["focal_identification"]
    assert [q.split(":")[0] for q in split["gauge_invariant"]] == [
        "direction_map",
        "inter-star angles",
    ]
    assert "not identified" in calibration["lookup_grid_frame"]
    assert "not identified" in calibration["opencv"].get("frame", "not identified")
    # the model-selection spread enters the budget of the principal point
    lines = section["uncertainty"]["budgets"]["principal_point_x_px"]["contributions"]
    assert any(c["name"] == "model selection" for c in lines)


def test_ftheta_with_prior_recovers_the_axis_point(ftheta):
    _, (section, calibration) = ftheta
    _check_prior_targets(section, calibration, HOLDOUT_MAX_PX["lens-ftheta"])


@pytest.mark.parametrize("bench", ["lens-radial", "lens-decentred", "lens-map"])
def test_other_benches_with_prior(sim_run, bench):
    section, calibration = _results(_run(sim_run, bench, prior=True))
    _check_prior_targets(
        section, calibration, HOLDOUT_MAX_PX.get(bench, MAP_REDUCED_HOLDOUT_MAX_PX)
    )
