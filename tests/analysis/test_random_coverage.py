"""Coverage of stated single-frame sigmas by the frame-to-frame scatter (analytic truth)."""

from __future__ import annotations

import numpy as np

from station.analysis.scurve import random_error_coverage


def test_honest_sigmas_cover_as_the_normal_distribution_says():
    rng = np.random.default_rng(11)
    n, f = 400, 20
    sigma = rng.uniform(0.01, 0.03, (n, 1, 2)) * np.ones((1, f, 1))
    frames = rng.uniform(0, 1, (n, 1, 2)) + rng.normal(0.0, 1.0, (n, f, 2)) * sigma
    cov = random_error_coverage(frames, sigma)
    # 8000 frames per axis: binomial sd 0.0052 (68 %) and 0.0023 (95 %); bounds > 4 sd
    for axis in "xy":
        assert cov[f"frames_{axis}"] == n * f
        assert abs(cov[f"within_1_sigma_{axis}"] - 0.6827) < 0.025
        assert abs(cov[f"within_2_sigma_{axis}"] - 0.9545) < 0.012
        assert abs(cov[f"z_rms_{axis}"] - 1.0) < 0.03
    optimistic = random_error_coverage(frames, sigma / 2)
    assert optimistic["within_1_sigma_x"] < 0.45


def test_single_frames_and_missing_sigmas_give_no_figure():
    assert random_error_coverage(np.zeros((3, 1, 2)), np.ones((3, 1, 2))) == {}
    cov = random_error_coverage(
        np.random.default_rng(1).normal(size=(5, 4, 2)), np.full((5, 4, 2), np.nan)
    )
    assert cov == {}
