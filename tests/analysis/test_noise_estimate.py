"""The noise model estimated from darks and lit frames matches the detector that made them."""

import numpy as np
import pytest

from station.analysis.noise import estimate_noise_model


def test_read_noise_bias_and_gain_are_recovered():
    rng = np.random.default_rng(11)
    gain, read_e, bias = 2.0, 6.0, 100.0
    dark = bias + rng.normal(0, read_e / gain, (20, 15, 15))
    yy, xx = np.mgrid[:15, :15]
    signal_e = 30000 * np.exp(-((xx - 7) ** 2 + (yy - 7) ** 2) / 4.0) / (4 * np.pi)
    stacks = [
        bias + (rng.poisson(signal_e, (20, 15, 15)) + rng.normal(0, read_e, (20, 15, 15))) / gain
        for _ in range(30)
    ]
    model = estimate_noise_model(dark, stacks)
    assert model.bias_adu == pytest.approx(bias, abs=0.1)
    assert model.read_noise_adu == pytest.approx(read_e / gain, rel=0.05)
    assert model.gain_e_per_adu == pytest.approx(gain, rel=0.05)
