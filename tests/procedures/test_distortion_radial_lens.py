"""The distortion procedure on a lens with purely radial distortion (sim-he2011 with
p1 = p2 = p3 = 0): the brown p3 is undetermined, and the analysis fixes and reports it instead
of failing (with `[sim] seed` 1, 2 or 3 this run ended in "the brown fit did not converge").
Reduced run: 9 x 9 points x 3 frames, Gaussian centroids, no rolls."""

from __future__ import annotations

import json
import tomllib

import pytest

from station.configs import shipped_config

# sim-he2011 without its decentring terms, on a draw on which the brown fit used to fail
RADIAL = {"sim": {"seed": 1, "geometry": {"distortion": {"p1": 0.0, "p2": 0.0, "p3": 0.0}}}}


@pytest.mark.timeout(300)
def test_radial_only_lens_is_calibrated_with_p3_fixed(sim_run):
    shipped = tomllib.loads(shipped_config("sim-he2011").read_text(encoding="utf-8"))["sim"]
    assert shipped["seed"] == 2011  # the edits replace the shipped terms, none is added
    assert all(shipped["geometry"]["distortion"][p] != 0 for p in ("p1", "p2", "p3"))
    # 9 x 9 points x 3 frames, gauss, no rolls
    run_dir = sim_run("sim-he2011", "distortion", "sky-small", config_edits=RADIAL)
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
