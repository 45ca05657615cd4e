"""Build centroid algorithms for a bench: the config supplies what an algorithm must know.

`epsf_model` fits a pupil-phase + pixel-aperture model to the reference grid and needs the
optics that are known on any bench (F-number, pitch, wavelengths): they come from the
config's `[sensor]`, never from the simulator's truth. Its order (Noll terms, pixel-response
terms) is chosen from the reference grid against the noise (`epsf_model_order`).
"""

from __future__ import annotations

from station.analysis.centroid import NoiseModel
from station.analysis.centroiders import ALGORITHMS, make_centroider
from station.analysis.epsf import ReferenceEpsf
from station.analysis.epsf_model import PupilModel, PupilOptics, fit_pupil_model
from station.analysis.epsf_order import OrderSelection, reference_variance, select_model_order
from station.config import BenchConfig


def bench_optics(config: BenchConfig) -> PupilOptics:
    """The optics known on any bench (from `[sensor]`), for model-based ePSF estimates."""
    wavelengths_nm, weights = config.sensor.wavelengths_nm()
    return PupilOptics(
        f_number=config.sensor.f_number,
        pitch_um=config.sensor.pixel_pitch_um,
        wavelengths_nm=wavelengths_nm,
        weights=weights,
    )


def bench_centroider(
    name: str,
    optics: PupilOptics,
    reference: ReferenceEpsf | None = None,
    noise: NoiseModel | None = None,
    **options,
):
    """`make_centroider` with the bench's known `optics` (`bench_optics`) for model-based
    algorithms (``epsf_model`` without its own ``optics`` or ``model`` option)."""
    if name == "epsf_model" and "optics" not in options and "model" not in options:
        options["optics"] = optics
    return make_centroider(name, reference=reference, noise=noise, **options)


def epsf_model_order(
    optics: PupilOptics,
    reference: ReferenceEpsf,
    noise: NoiseModel,
    n_frames: int,
    n_dark: int = 0,
    start: PupilModel | None = None,
    noise_present: float = 1.0,
) -> OrderSelection:
    """The pupil model of the bench's known `optics` (or of ``start``'s optics, from ``start``)
    fitted to ``reference`` (grid images that are means of ``n_frames`` frames less the mean of
    ``n_dark`` dark frames, pixel noise ``noise``), its order grown until chi2/dof reaches the
    noise (`station.analysis.epsf_order`; ``noise_present`` as in `noise_reached`).

    Parameters
    ----------
    optics : PupilOptics
        The optics the config states (`bench_optics`).
    reference : ReferenceEpsf
        The reference ePSF of the grid.
    noise : NoiseModel
        Pixel noise of one frame (ADU).
    n_frames, n_dark : int
        Frames averaged per grid image, and dark frames subtracted (0: none).
    start : PupilModel or None
        A model to start from (its optics and terms); None: the base Noll set of `optics`.
    noise_present : float
        The fraction of the modelled noise the grid images carry (1: as modelled).

    Returns
    -------
    OrderSelection
        The chosen order, its fit and chi2/dof, and the steps that grew it.
    """
    if start is None:
        base = fit_pupil_model(reference, optics)
    else:
        base = fit_pupil_model(reference, start.optics, start=start)
    variance = reference_variance(reference, noise, n_frames, n_dark)
    return select_model_order(reference, base, variance, noise_present=noise_present)


def algorithm_problems(names: str | tuple[str, ...]) -> list[str]:
    """The names in `names` (one, or a list parameter's tuple) that are no centroid algorithm
    (`station.analysis.centroiders.ALGORITHMS`): a procedure's `Param(check=...)`."""
    listed = (names,) if isinstance(names, str) else names
    return [
        f"unknown centroid algorithm {name!r}; choose from {', '.join(ALGORITHMS)}"
        for name in listed
        if name not in ALGORITHMS
    ]
