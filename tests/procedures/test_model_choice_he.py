"""Model choice on the He bench (configs/sim-he2011.toml, a Brown lens), on a reduced run: the
tie rule of `select_model` picks brown, and results.json and calibration.json record the rule
and the tie (issue 22)."""

from __future__ import annotations

import json
from pathlib import Path

from station.app.runner import run_single
from station.config import load_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
REDUCED = {"grid_n": 7, "frames_per_point": 3, "reference.frames_per_position": 3, "roll_steps": 0}


def test_he_bench_chooses_brown_and_records_the_tie(tmp_path):
    config = load_config(CONFIGS / "sim-he2011.toml")
    run_dir = run_single(
        "distortion", config, tmp_path, REDUCED, name="he", progress_mode="quiet", report=False
    )
    section = json.loads((run_dir / "results.json").read_text())["distortion"]
    assert "error" not in section, section
    assert section["model"] == "brown"
    tie = section["model_selection"]
    assert tie["chosen"] == "brown" and tie["model_stated"] is False
    assert "brown" in tie["tied"] and "pinhole" not in tie["tied"]
    models = section["models"]
    tied_params = [models[label]["n_params"] for label in tie["tied"]]
    assert models["brown"]["n_params"] == min(tied_params)
    for label in tie["tied"]:
        assert models[label]["holdout_rms_px"] <= tie["tie_limit_px"]
        assert 0 < models[label]["holdout_sigma_px"] < models[label]["holdout_rms_px"]
    calibration = json.loads((run_dir / "calibration.json").read_text())
    assert calibration["parameter_split"]["model_selection"] == tie
