"""The S-curve's random error against the Cramer-Rao bound (issue 10 F, noise on), in-family
bench configs/sim-cao2019.toml (seed 2019), reduced scan: 10 x 10 positions 0.1 px apart (every
sub-pixel phase of one pixel period), 6 frames each, the default reference grid.

The random error is the single-frame scatter pooled over positions, 100 x 5 = 500 degrees of
freedom: its relative standard deviation is 1 / sqrt(2 * 500) = 0.032, so the 1.15 target sits
4.7 sigma above an efficient fit (ratio 1) and the lower limit 4 sigma (+ 0.03 for the S-curve's
slope, which scales a biased estimator's bound) below it. Over a whole pixel period the slope
averages to 1, so no fit can beat the pooled bound by more than that. The bound is computed from the
run's estimated reference ePSF (the results' ``cramer_rao``) and from the true ePSF, the
simulator's renderer (`bench.robustness.true_cramer_rao`); the two agree within
`BOUND_TOLERANCE` (the estimated noise model's gain and the reference's own shape differ from the
truth by a few per cent). Full-size figures: ``bench/robustness.py --noise on``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.robustness import true_cramer_rao
from tests.shipped import NOISE_OFF

pytestmark = pytest.mark.slow

WEIGHTED_FITS = ("resampling", "epsf_model")
SCAN = {
    "scan": "grid",
    "span_x_px": 0.875,
    "span_y_px": 0.875,
    "step_px": 0.125,
    "frames_per_position": 9,
}
DOF = 64 * 8
RATIO_MAX = 1.15
RATIO_MIN = 1 - 4 / np.sqrt(2 * DOF) - 0.03
BOUND_TOLERANCE = 0.10  # relative, estimated against true ePSF bound


def _section(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())["scurve"]


def test_weighted_fits_reach_the_cramer_rao_bound(sim_run):
    assert 4 / np.sqrt(2 * DOF) <= RATIO_MAX - 1  # the target is meaningful at this size
    # the shipped bench, noise on
    run_dir = sim_run("sim-cao2019", "scurve", algorithms=",".join(WEIGHTED_FITS), **SCAN)
    section = _section(run_dir)
    bound = section["cramer_rao"]
    assert bound["from"] == "estimated reference ePSF" and bound["positions"] == 64
    estimated = np.array([bound["sigma_x_px"], bound["sigma_y_px"]])
    true = np.array(true_cramer_rao(run_dir))
    print(f"\nCRB x / y px: estimated ePSF {estimated}, true ePSF {true}")
    assert estimated == pytest.approx(true, rel=BOUND_TOLERANCE)
    for name in WEIGHTED_FITS:
        stats = section["algorithms"][name]
        for k, axis in enumerate("xy"):
            ratio = stats[f"crb_ratio_{axis}"]
            assert ratio == pytest.approx(stats[f"random_{axis}_px"] / estimated[k], rel=1e-12)
            ratio_true = stats[f"random_{axis}_px"] / true[k]
            print(f"{name} {axis}: random / CRB {ratio:.3f} (estimated), {ratio_true:.3f} (true)")
            assert ratio <= RATIO_MAX and ratio_true <= RATIO_MAX
            assert ratio_true >= RATIO_MIN  # no fit beats the bound


def test_noise_free_run_states_the_bound_but_no_ratio(sim_run):
    """Noise off, noise stated: the bound is that of the stated noise; the frames of a position
    are identical, so the random error is 0 and the ratio is null."""
    params = {**SCAN, "frames_per_position": 2, "read_noise_adu": 2.5, "gain_e_per_adu": 2.0}
    algorithms = ",".join(WEIGHTED_FITS)
    run_dir = sim_run(
        "sim-cao2019", "scurve", config_edits=NOISE_OFF, algorithms=algorithms, **params
    )
    section = _section(run_dir)
    bound = section["cramer_rao"]
    assert bound["read_noise_adu"] == 2.5 and bound["gain_e_per_adu"] == 2.0
    assert 0.001 < bound["sigma_x_px"] < 0.01 and 0.001 < bound["sigma_y_px"] < 0.01
    for name in WEIGHTED_FITS:
        stats = section["algorithms"][name]
        # bit-exact: (x + x) / 2 == x in IEEE arithmetic: two identical frames, variance exactly 0
        assert stats["random_x_px"] == 0.0
        assert stats["crb_ratio_x"] is None and stats["crb_ratio_y"] is None
