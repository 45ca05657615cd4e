"""The distortion analysis's noise model: bias and read noise from the dark, never from lit
frames; refused without a dark, or on noise-free frames unless the noise is stated."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from procedures.distortion import Distortion
from procedures.distortion.analysis import _noise_model
from station.errors import AnalysisError

BIAS_ADU, READ_ADU, GAIN = 100.0, 5.0, 2.0


def _steps(noisy: bool, n_frames: int = 8):
    """A dark stack and lit stacks (a flat 2000 ADU signal over the bias), [n, 8, 8] uint16."""
    rng = np.random.default_rng(0)

    def stack(signal_adu: float):
        mean = np.full((n_frames, 8, 8), BIAS_ADU + signal_adu)
        if noisy:
            mean = mean + rng.normal(0, READ_ADU, mean.shape)
            mean = mean + rng.normal(0, np.sqrt(signal_adu / GAIN), mean.shape)
        return SimpleNamespace(frames=np.round(mean).astype(np.uint16))

    return [stack(0.0)], [stack(2000.0) for _ in range(3)]


def _proc(**params):
    return SimpleNamespace(**{"read_noise_adu": 0.0, "gain_e_per_adu": 0.0, **params})


def test_noise_model_comes_from_the_dark_and_the_photon_transfer():
    dark, lit = _steps(noisy=True)
    noise, source = _noise_model(_proc(), dark, lit)
    assert noise.bias_adu == pytest.approx(BIAS_ADU, abs=1.0)  # not the lit frames' 2100 ADU
    assert noise.read_noise_adu == pytest.approx(READ_ADU, rel=0.15)
    assert noise.gain_e_per_adu == pytest.approx(GAIN, rel=0.25)
    assert source == {
        "bias": "dark",
        "read_noise": "dark",
        "gain": "photon transfer of the field frames",
    }


def test_no_dark_is_refused_even_with_the_noise_stated():
    _, lit = _steps(noisy=True)
    with pytest.raises(AnalysisError, match="no dark.*dark_frames >= 2"):
        _noise_model(_proc(read_noise_adu=5.0, gain_e_per_adu=2.0), [], lit)
    dark, _ = _steps(noisy=True, n_frames=1)
    with pytest.raises(AnalysisError, match="no dark"):
        _noise_model(_proc(), dark, lit)


def test_noise_free_frames_are_refused_unless_the_noise_is_stated():
    dark, lit = _steps(noisy=False)
    with pytest.raises(AnalysisError, match="no temporal noise.*-p read_noise_adu"):
        _noise_model(_proc(), dark, lit)
    with pytest.raises(AnalysisError, match="no temporal noise"):
        _noise_model(_proc(read_noise_adu=5.0), dark, lit)  # the gain alone is not estimable
    noise, source = _noise_model(_proc(read_noise_adu=5.0, gain_e_per_adu=2.0), dark, lit)
    assert (noise.read_noise_adu, noise.gain_e_per_adu, noise.bias_adu) == (5.0, 2.0, BIAS_ADU)
    assert source["read_noise"] == source["gain"] == "stated"


def test_the_procedure_takes_the_noise_parameters():
    params = Distortion.params()
    assert {"read_noise_adu", "gain_e_per_adu"} <= set(params)
