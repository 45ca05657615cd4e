"""The distortion procedure on a lens with purely radial distortion (sim-he2011 with
p1 = p2 = p3 = 0): the brown p3 is undetermined, and the analysis fixes and reports it instead
of failing (with `[sim] seed` 1, 2 or 3 this run ended in "the brown fit did not converge").
Reduced run: 9 x 9 points x 3 frames, Gaussian centroids, no rolls."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from station.app.presets import preset
from station.app.runner import run_single
from station.config import load_config_text

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"


@pytest.mark.timeout(300)
def test_radial_only_lens_is_calibrated_with_p3_fixed(tmp_path):
    text = (CONFIGS / "sim-he2011.toml").read_text()
    text, n = re.subn(r"(?m)^(p[123]) = .*$", r"\1 = 0.0", text)
    assert n == 3 and "seed = 2011" in text
    text = text.replace("seed = 2011", "seed = 1")  # a draw on which the brown fit used to fail
    params = preset("distortion", "sky-small")  # 9 x 9 points x 3 frames, gauss, no rolls
    run_dir = run_single(
        "distortion",
        load_config_text(text, "sim-he2011-radial.toml"),
        tmp_path,
        params,
        name="radial",
        progress_mode="quiet",
        report=False,
    )
    section = json.loads((run_dir / "results.json").read_text())["distortion"]
    assert "error" not in section, section["error"]["message"]
    assert section["models_dropped"] == {}
    for label in ("brown", "partition"):
        assert section["models"][label]["status"] == "fitted; fixed: p3"
    if section["model"] in ("brown", "partition"):
        assert section["fixed_parameters"]["p3"].startswith("undetermined")
    calibration = json.loads((run_dir / "calibration.json").read_text())
    assert calibration["model"]["fixed_parameters"] == section["fixed_parameters"]
    truth = section["truth"]
    assert abs(truth["focal_error_sigmas"]) <= 4.0
    assert section["holdout_rms_px"] <= 0.05
