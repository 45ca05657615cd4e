"""The one noise-model rule (procedures.noise_rule): stated, partly stated, estimated, none."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from procedures.distortion import Distortion
from procedures.distortion.analysis import _noise_model
from procedures.noise_rule import (
    ESTIMATED,
    NONE,
    PARTLY_STATED,
    STATED,
    NoiseStatement,
    resolve_noise,
)
from station.errors import AnalysisError

BIAS_ADU, READ_ADU, GAIN = 100.0, 5.0, 2.0


def _stacks(noisy: bool, n_frames: int = 8):
    """A dark stack and three lit stacks (2000 ADU over the bias), [n, 8, 8] ADU, fixed seed."""
    rng = np.random.default_rng(0)

    def stack(signal_adu: float):
        mean = np.full((n_frames, 8, 8), BIAS_ADU + signal_adu)
        if noisy:
            mean = mean + rng.normal(0, READ_ADU, mean.shape)
            mean = mean + rng.normal(0, np.sqrt(signal_adu / GAIN), mean.shape)
        return np.round(mean)

    return stack(0.0), [stack(2000.0) for _ in range(3)]


@pytest.mark.parametrize(
    ("read_noise_adu", "gain_e_per_adu", "label"),
    [
        (0.0, 0.0, ESTIMATED),
        (3.0, 0.0, PARTLY_STATED),
        (0.0, 4.0, PARTLY_STATED),
        (3.0, 4.0, STATED),
    ],
)
def test_labels_and_stated_terms_replace_the_estimate(read_noise_adu, gain_e_per_adu, label):
    dark, lit = _stacks(noisy=True)
    resolved = resolve_noise(NoiseStatement(read_noise_adu, gain_e_per_adu), dark, lit)
    assert resolved.source == label
    model = resolved.require()
    estimate = resolved.estimate
    assert estimate.read_noise_adu == pytest.approx(READ_ADU, rel=0.15)
    assert estimate.gain_e_per_adu == pytest.approx(GAIN, rel=0.25)
    assert model.read_noise_adu == (read_noise_adu or estimate.read_noise_adu)
    assert model.gain_e_per_adu == (gain_e_per_adu or estimate.gain_e_per_adu)
    assert model.bias_adu == pytest.approx(BIAS_ADU, abs=1.0)  # the dark's, not the lit frames'
    assert resolved.terms["read_noise"] == ("stated" if read_noise_adu else "dark")
    assert resolved.terms["gain"] == (
        "stated" if gain_e_per_adu else "photon transfer of the lit frames"
    )


def test_dark_subtracted_frames_take_bias_zero():
    dark, lit = _stacks(noisy=True)
    model = resolve_noise(NoiseStatement(), dark, lit, "scan frames", bias_adu=0.0).require()
    assert model.bias_adu == 0.0


def test_noise_free_frames_have_no_model_unless_stated_in_full():
    dark, lit = _stacks(noisy=False)
    for statement in (NoiseStatement(), NoiseStatement(read_noise_adu=5.0)):
        resolved = resolve_noise(statement, dark, lit)
        assert resolved.model is None and resolved.source == NONE
        with pytest.raises(AnalysisError, match="no temporal noise.*-p read_noise_adu"):
            resolved.require()
    resolved = resolve_noise(NoiseStatement(5.0, 2.0), dark, lit)
    assert resolved.source == STATED
    assert (resolved.model.read_noise_adu, resolved.model.gain_e_per_adu) == (5.0, 2.0)


def test_without_a_dark_the_read_noise_comes_from_the_lit_frames():
    _, lit = _stacks(noisy=True)
    resolved = resolve_noise(NoiseStatement(), None, lit, "grid frames")
    assert resolved.terms == {
        "bias": "grid frames",
        "read_noise": "grid frames",
        "gain": "photon transfer of the grid frames",
    }


# The distortion analysis applies the rule: bias and read noise from the dark, never from lit
# frames; refused without a dark, or on noise-free frames unless the noise is stated.


def _steps(noisy: bool, n_frames: int = 8):
    """`_stacks` as the distortion analysis takes them: steps holding uint16 frames."""
    dark, lit = _stacks(noisy, n_frames)
    return [SimpleNamespace(frames=dark.astype(np.uint16))], [
        SimpleNamespace(frames=s.astype(np.uint16)) for s in lit
    ]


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
