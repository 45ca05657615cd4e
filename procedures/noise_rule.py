"""The one rule by which every procedure resolves the pixel noise model of its frames.

Each term is stated (a procedure's ``read_noise_adu`` / ``gain_e_per_adu`` > 0, e.g. from an
EMVA 1288 test) or estimated from the frames (`station.analysis.noise.estimate_noise_model`):
the bias and the read noise from the dark (at least 2 frames; else from the first lit stack),
the gain from the photon transfer of the lit frames. A stated term replaces the estimate.

The model's `source` is one label of `SOURCES`: ``stated`` (both terms), ``partly stated``
(one), ``estimated`` (neither), or ``none``: the dark shows no temporal noise (read noise below
`MIN_READ_NOISE_ADU`, a noise-free simulation) and the noise is not stated in full, so there is
no model (the caller decides: register model-free, or refuse with `NoNoiseModel`'s message).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from procedures.base import Param
from station.analysis.centroid import NoiseModel
from station.analysis.noise import estimate_noise_model
from station.errors import AnalysisError

MIN_READ_NOISE_ADU = 0.1  # temporal rms of a dark whose pixels barely change: no noise to measure
STATED, PARTLY_STATED, ESTIMATED, NONE = "stated", "partly stated", "estimated", "none"
SOURCES = (STATED, PARTLY_STATED, ESTIMATED, NONE)


def read_noise_param() -> Param:
    """A procedure's ``read_noise_adu`` parameter: the stated read noise (ADU), 0: from the dark."""
    return Param(
        0.0,
        minimum=0.0,
        unit="ADU",
        stage="analysis",
        help="fixed read noise (e.g. EMVA 1288); 0: from the dark",
    )


def gain_param(lit_frames: str) -> Param:
    """A procedure's ``gain_e_per_adu`` parameter: the stated conversion gain (e-/ADU), 0: from
    the photon transfer of `lit_frames` (named in the help, e.g. ``scan``)."""
    return Param(
        0.0,
        minimum=0.0,
        unit="e-/ADU",
        stage="analysis",
        help=f"fixed conversion gain; 0: from the {lit_frames} frames",
    )


@dataclass(frozen=True)
class NoiseStatement:
    """The noise as the operator states it: read noise (ADU) and conversion gain (e-/ADU);
    0 means not stated (estimated from the frames)."""

    read_noise_adu: float = 0.0
    gain_e_per_adu: float = 0.0

    @property
    def complete(self) -> bool:
        """Both terms stated."""
        return self.read_noise_adu > 0 and self.gain_e_per_adu > 0

    @property
    def label(self) -> str:
        """``stated``, ``partly stated`` or ``estimated``: how many terms are stated."""
        given = (self.read_noise_adu > 0) + (self.gain_e_per_adu > 0)
        return (ESTIMATED, PARTLY_STATED, STATED)[given]


@dataclass(frozen=True)
class ResolvedNoise:
    """The noise model (None when `source` is ``none``), its `source` label (`SOURCES`), where
    each term comes from (`terms`: ``bias`` / ``read_noise`` / ``gain``), and the estimate from
    the frames (ADU, e-/ADU) before any stated term replaced it."""

    model: NoiseModel | None
    source: str
    terms: dict[str, str]
    estimate: NoiseModel

    def require(self) -> NoiseModel:
        """The model; `AnalysisError` naming the parameters to state when there is none."""
        if self.model is None:
            raise AnalysisError(no_noise_message(self.estimate))
        return self.model


def no_noise_message(estimate: NoiseModel) -> str:
    """Why there is no noise model and what to do (the refusal's text)."""
    return (
        f"the dark shows no temporal noise (read noise {estimate.read_noise_adu:.2g} ADU < "
        f"{MIN_READ_NOISE_ADU} ADU): noise-free frames have no noise model to estimate, and "
        "the centroid weights would be wrong. State it with -p read_noise_adu=... "
        "-p gain_e_per_adu=... (e.g. from an EMVA 1288 test)."
    )


def resolve_noise(
    statement: NoiseStatement,
    dark_frames: np.ndarray | None,
    lit_stacks: list[np.ndarray],
    lit_name: str = "lit frames",
    bias_adu: float | None = None,
) -> ResolvedNoise:
    """The noise model of the frames by the rule of the module docstring.

    Parameters
    ----------
    statement : NoiseStatement
        The stated read noise (ADU) and gain (e-/ADU); 0: estimate that term.
    dark_frames : ndarray, shape (n, rows, cols), or None
        The dark stack (ADU); fewer than 2 frames: bias and read noise from the first lit stack.
    lit_stacks : list of ndarray, each shape (n, rows, cols)
        Stacks of lit frames of one position each (ADU), for the photon transfer.
    lit_name : str
        What the lit frames are, for `ResolvedNoise.terms` (``photon transfer of the ...``).
    bias_adu : float or None
        The model's bias (ADU): None keeps the estimate; 0 for dark-subtracted frames.

    Returns
    -------
    ResolvedNoise
        The model (None when the frames hold no noise and the statement is not complete), its
        source label and where each term comes from.
    """
    dark = dark_frames is not None and len(dark_frames) >= 2
    read_from = "dark" if dark else lit_name
    terms = {
        "bias": read_from,
        "read_noise": STATED if statement.read_noise_adu > 0 else read_from,
        "gain": STATED if statement.gain_e_per_adu > 0 else f"photon transfer of the {lit_name}",
    }
    estimate = estimate_noise_model(dark_frames, lit_stacks)
    if estimate.read_noise_adu < MIN_READ_NOISE_ADU and not statement.complete:
        return ResolvedNoise(None, NONE, terms, estimate)
    model = NoiseModel(
        read_noise_adu=statement.read_noise_adu or estimate.read_noise_adu,
        gain_e_per_adu=statement.gain_e_per_adu or estimate.gain_e_per_adu,
        bias_adu=estimate.bias_adu if bias_adu is None else bias_adu,
    )
    return ResolvedNoise(model, statement.label, terms, estimate)
