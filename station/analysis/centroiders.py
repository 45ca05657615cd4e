"""The registry of centroid algorithms: every algorithm is listed here once, with what it does,
how it is built and whether it needs a reference ePSF. Everything else (the S-curve default
list, parameter checks, the CLI) reads `ALGORITHMS` from here."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from station.analysis.centroid import (
    Centroider,
    CogCentroider,
    CogSineCentroider,
    CogThresholdCentroider,
    NoiseModel,
)
from station.analysis.centroid_fit import EpsfModelCentroider, GaussCentroider, ResamplingCentroider
from station.errors import AnalysisError


@dataclass(frozen=True)
class Algorithm:
    """One registered centroid algorithm."""

    description: str
    factory: type[Centroider]
    needs_reference: bool = False


ALGORITHMS: dict[str, Algorithm] = {
    "cog": Algorithm("plain centre of gravity over the window", CogCentroider),
    "cog_threshold": Algorithm(
        "background-subtracted, thresholded centre of gravity", CogThresholdCentroider
    ),
    "cog_sine": Algorithm("thresholded CoG with sine (S-curve) compensation", CogSineCentroider),
    "gauss": Algorithm("pixel-integrated 2-D Gaussian fit with background (LM)", GaussCentroider),
    "resampling": Algorithm(
        "least-squares fit of the sinc-resampled reference ePSF (Cao et al.)",
        ResamplingCentroider,
        needs_reference=True,
    ),
    "epsf_model": Algorithm(
        "resampling fit of a pupil-phase + pixel-aperture ePSF model fitted to the grid",
        EpsfModelCentroider,
        needs_reference=True,
    ),
}


def make_centroider(
    name: str, reference: Any = None, noise: NoiseModel | None = None, **options: Any
) -> Centroider:
    """Build a centroider.

    Parameters
    ----------
    name : str
        One of `ALGORITHMS`.
    reference : ReferenceEpsf or None
        The reference ePSF of the algorithms that need one (resampling, epsf_model).
    noise : NoiseModel or None
        Pixel noise model (ADU) for weighted fits; None: unweighted.
    **options
        The algorithm's own options.

    Returns
    -------
    Centroider
        A callable ``(windows [n, h, w] or [h, w] ADU, col0, row0) -> CentroidResult`` (px).
    """
    if name not in ALGORITHMS:
        raise AnalysisError(
            f"unknown centroid algorithm {name!r}; choose one of {list(ALGORITHMS)}."
        )
    algorithm = ALGORITHMS[name]
    if algorithm.needs_reference:
        if reference is None:
            raise AnalysisError(
                f"{name} needs a reference ePSF: build one with build_reference_epsf "
                "from the M x M grid and pass reference=..."
            )
        return algorithm.factory(reference, noise=noise, **options)
    return algorithm.factory(noise=noise, **options)
