"""Where the config leaves the stage-to-detector rotation and scale open, the S-curve fit
estimates them (jointly with the pixel-period harmonics) and recovers the simulator's truth."""

import json

import pytest

from station.config import load_config_text
from station.runfile import Run

# sim-cao2019 with the rotation and scale left open, the simulated stage rotated and scaled
ROTATED = {
    "stage": {"axes": {"rotation_deg": None, "scale": None}},
    "sim": {"geometry": {"stage_to_detector_rotation_deg": 1.5, "stage_to_detector_scale": 1.01}},
}


def test_scurve_fits_an_unknown_stage_rotation_and_scale(sim_run):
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
    run_dir = sim_run("sim-cao2019", "scurve", config_edits=ROTATED, **params)
    config = load_config_text(Run.open(run_dir).config_text())
    assert config.stage.axes.rotation_deg is None and config.stage.axes.scale is None
    fit = json.loads((run_dir / "results.json").read_text())["scurve"]["algorithms"]["resampling"]
    # 66 positions over 2 x 1 px, ~0.006 px stage noise: over seeds 1-3 the fit scattered by
    # ~0.04 deg and ~0.001 in scale; the bounds are over 4 sigma
    assert fit["rotation_deg"] == pytest.approx(1.5, abs=0.25)
    assert fit["scale"] == pytest.approx(1.01, abs=0.004)
