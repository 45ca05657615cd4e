"""The noise model estimated from darks and lit frames matches the detector that made them."""

import numpy as np
import pytest

from station.analysis.centroid import NoiseModel
from station.analysis.noise import estimate_noise_model, noise_present_fraction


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


def _stacks(rng, noise: NoiseModel, n_frames: int, signal_adu: np.ndarray):
    """Lit and dark stacks [n, rows, cols] (bias 100 ADU) drawn with `noise`."""

    def draw(mean):
        shot = rng.poisson(np.broadcast_to(mean * noise.gain_e_per_adu, (n_frames, *mean.shape)))
        read = rng.normal(0.0, noise.read_noise_adu, (n_frames, *mean.shape))
        return 100.0 + shot / noise.gain_e_per_adu + read

    return [draw(s) for s in signal_adu], draw(np.zeros(signal_adu.shape[1:]))


def test_noise_present_fraction_is_one_for_frames_with_the_modelled_noise():
    rng = np.random.default_rng(7)
    noise = NoiseModel(2.5, 2.0, 0.0)
    yy, xx = np.mgrid[:15, :15]
    spot = 2000.0 * np.exp(-((xx - 7) ** 2 + (yy - 7) ** 2) / 4.0)
    lit, dark = _stacks(rng, noise, 20, np.stack([spot] * 16))
    # 16 x 225 pixel variances of 19 dof each (and the dark's): relative sd ~ 0.008
    assert noise_present_fraction(lit, dark, noise) == pytest.approx(1.0, abs=0.05)
    # judged against twice the read noise: the ratio of the summed variances, shot noise and all
    doubled = NoiseModel(5.0, 2.0, 0.0)
    expected = (noise.variance_adu2(spot).sum() + spot.size * 2.5**2) / (
        doubled.variance_adu2(spot).sum() + spot.size * 5.0**2
    )
    assert noise_present_fraction(lit, dark, doubled) == pytest.approx(expected, abs=0.05)


def test_noise_present_fraction_of_noise_free_and_single_frames():
    noise = NoiseModel(2.5, 2.0, 0.0)
    flat = np.full((20, 9, 9), 150.0)
    assert noise_present_fraction([flat] * 4, np.full((20, 9, 9), 100.0), noise) == 0.0
    assert noise_present_fraction([flat[:1]] * 4, np.full((20, 9, 9), 100.0), noise) == 1.0
