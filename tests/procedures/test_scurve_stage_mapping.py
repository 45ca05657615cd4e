"""Where the config leaves the stage-to-detector rotation and scale open, the S-curve fit
estimates them (jointly with the pixel-period harmonics) and recovers the simulator's truth."""

import json
import tomllib
from pathlib import Path

import pytest

from station.app.runner import run_single
from station.config import load_config_dict

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"


def test_scurve_fits_an_unknown_stage_rotation_and_scale(tmp_path):
    data = tomllib.loads((CONFIGS / "sim-cao2019.toml").read_text())
    del data["stage"]["axes"]["rotation_deg"], data["stage"]["axes"]["scale"]
    data["sim"]["geometry"]["stage_to_detector_rotation_deg"] = 1.5
    data["sim"]["geometry"]["stage_to_detector_scale"] = 1.01
    config = load_config_dict(data, "rotated")
    assert config.stage.axes.rotation_deg is None and config.stage.axes.scale is None
    params = {
        "scan": "grid",
        "frames_per_position": 4,
        "reference.frames_per_position": 4,
        "dark_frames": 4,
        "step_px": 0.2,
        "span_x_px": 2.0,
        "span_y_px": 1.0,
        "algorithms": "resampling",
    }
    run_dir = run_single(
        "scurve", config, tmp_path, params, name="rot", progress_mode="quiet", report=False
    )
    fit = json.loads((run_dir / "results.json").read_text())["scurve"]["algorithms"]["resampling"]
    # 66 positions over 2 x 1 px, ~0.006 px stage noise: over seeds 1-3 the fit scattered by
    # ~0.04 deg and ~0.001 in scale; the bounds are over 4 sigma
    assert fit["rotation_deg"] == pytest.approx(1.5, abs=0.25)
    assert fit["scale"] == pytest.approx(1.01, abs=0.004)
