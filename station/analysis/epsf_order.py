"""Model order of the pupil ePSF model chosen from the data (`station.analysis.epsf_model`).

Starting from the fitted base model, terms are added greedily: Zernike terms (Noll index) and
pixel-response parameters (charge diffusion variance, px**2; a linear intra-pixel sensitivity
gradient, 1/px along x and y). Each round scores every candidate by the chi2 drop that the
linearised fit predicts (one extra model evaluation per candidate), refits the model with the
best one and keeps it if the Bayesian information criterion ``BIC = chi2 + k ln n`` falls (else
tries the next best, `TRIALS_PER_ROUND` in all).
It stops when chi2/dof reaches the noise (within 4 sigma of what the noise alone gives:
``p + 4 sqrt(2 / dof)``, with ``p`` the fraction of the modelled noise variance that the data
carry, 1 for real frames, 0 for noise-free simulated frames judged against a stated noise), no
candidate lowers the BIC, or the candidates are used up.

chi2 is computed against a pixel noise model (`NoiseModel`, ADU): the variance of a reference
sample (unit-normalised ePSF, see `station.analysis.epsf`) is ``var_adu(f * flux) / (flux**2
n_frames)`` with ``f`` the sample, ``flux`` the reference's mean window flux (ADU) and
``n_frames`` the frames averaged per grid image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

from station.analysis.centroid import NoiseModel
from station.analysis.epsf import ReferenceEpsf
from station.analysis.epsf_model import (
    _LINEAR_ACQUIRE,
    _LINEAR_QUANTITY,
    PIXEL_BOUNDS,
    PIXEL_TERMS,
    PupilModel,
    PupilOptics,
    _Engine,
    _sample,
    free_pixel_terms,
)
from station.analysis.linear_solve import solve_least_squares
from station.errors import AnalysisError

CANDIDATE_NOLL = (9, 10, 12, 13, 14, 15, 16, 22)
TRIALS_PER_ROUND = 2  # refits tried per round, best predicted first
CANDIDATE_PIXEL = (("diffusion_var_px2",), ("gradient_x_per_px", "gradient_y_per_px"))


def reference_variance(
    reference: ReferenceEpsf, noise: NoiseModel, n_frames: int, n_dark: int = 0
) -> np.ndarray:
    """Noise variance of every reference sample (sample units, ``[rows, cols]``) for grid images
    that are means of ``n_frames`` frames with pixel noise ``noise`` (ADU), less the mean of
    ``n_dark`` dark frames (their read noise; 0: none subtracted).

    Parameters
    ----------
    reference : ReferenceEpsf
        The reference (samples sum to M**2; `flux_adu` converts them to ADU).
    noise : NoiseModel
        Pixel noise of one frame (ADU).
    n_frames, n_dark : int
        Frames averaged per grid image; dark frames averaged and subtracted (0: none).

    Returns
    -------
    array [rows, cols]
        Variance of each sample (sample units squared).
    """
    flux = reference.flux_adu
    var_adu = noise.variance_adu2(np.maximum(reference.samples, 0.0) * flux) / max(int(n_frames), 1)
    if n_dark > 0:
        var_adu += noise.read_noise_adu**2 / n_dark
    return var_adu / flux**2


def noise_reached(chi2_dof: float, dof: int, noise_present: float = 1.0) -> bool:
    """chi2/dof within 4 sigma of what the noise alone gives: ``noise_present`` (the fraction of
    the modelled noise variance that the data carry: 1 for frames with the noise they are
    judged against, 0 for noise-free simulated frames judged against a stated noise) plus the
    misfit that noise would hide, ``4 sqrt(2 / dof)``.

    Parameters
    ----------
    chi2_dof : float
        chi2 per degree of freedom of the fit, against the modelled noise.
    dof : int
        Degrees of freedom.
    noise_present : float
        Fraction of the modelled noise variance in the data (0 to 1).

    Returns
    -------
    bool
        True when the fit is as good as the noise allows.
    """
    return chi2_dof <= noise_present + 4.0 * math.sqrt(2.0 / max(dof, 1))


@dataclass
class OrderStep:
    """One accepted model: the term added (None for the base), its chi2, dof and BIC."""

    added: str | None
    chi2: float
    dof: int
    bic: float

    def to_dict(self) -> dict:
        """JSON-ready form of the step.

        Returns
        -------
        dict
            ``added`` (the term added; None for the base model), ``chi2``, ``dof``, ``bic``.
        """
        return {"added": self.added, "chi2": self.chi2, "dof": self.dof, "bic": self.bic}


@dataclass
class OrderSelection:
    """The chosen model, its fit statistics against the noise and the residual map."""

    model: PupilModel
    chi2: float
    dof: int
    residual: np.ndarray  # reference minus model, sample units [rows, cols]
    normalised_residual: np.ndarray  # residual / noise sigma
    steps: list[OrderStep] = field(default_factory=list)
    noise_present: float = 1.0  # fraction of the modelled noise variance the data carry
    dropped_terms: list[dict[str, str]] = field(default_factory=list)  # candidates undetermined

    @property
    def chi2_dof(self) -> float:
        return self.chi2 / max(self.dof, 1)

    @property
    def reached_noise(self) -> bool:
        return noise_reached(self.chi2_dof, self.dof, self.noise_present)

    def terms(self) -> dict:
        """The model's free terms: Noll indices and fitted pixel-response values.

        Returns
        -------
        dict
            ``noll`` (list of Noll indices), ``pixel_response`` (non-zero terms by name: px**2,
            per px), ``dropped_terms`` (candidates the data did not determine, with the reason).
        """
        o = self.model.optics
        return {
            "noll": list(o.noll),
            "pixel_response": {k: getattr(o, k) for k in PIXEL_TERMS if getattr(o, k) != 0.0},
            "dropped_terms": list(self.dropped_terms),
        }


class _Fit:
    """Weighted fit of Zernike terms, fill factor, shift and free pixel terms to a reference
    (flux and background solved linearly); parameter vector ``[coefs, aperture, sx, sy,
    pixel...]``."""

    def __init__(self, reference: ReferenceEpsf, sigma: np.ndarray):
        rows, cols = reference.samples.shape
        self.m = reference.oversampling
        self.shape = (rows, cols)
        self.engines: dict[tuple[int, ...], _Engine] = {}  # per Noll set
        self.reference = reference
        self.sigma = sigma.ravel()
        u0, v0 = reference.origin_x_px, reference.origin_y_px
        self.fu = (u0 * self.m) % 1.0 / self.m
        self.fv = (v0 * self.m) % 1.0 / self.m

    def model(self, optics: PupilOptics, params: np.ndarray, free_pixel: tuple[str, ...]):
        """Model samples (flattened) and the linear (flux, background)."""
        n_z = len(optics.noll)
        pixel = {k: getattr(optics, k) for k in PIXEL_TERMS}
        pixel.update(zip(free_pixel, params[n_z + 3 :], strict=True))
        engine = self.engines.get(optics.noll)
        if engine is None:
            engine = _Engine(optics, max(self.shape) // self.m, self.m)
            self.engines[optics.noll] = engine
        img = engine.epsf(
            params[:n_z],
            params[n_z],
            params[n_z + 1] - self.fu,
            params[n_z + 2] - self.fv,
            pixel=tuple(pixel[k] for k in PIXEL_TERMS),
        )
        ref = self.reference
        rows, cols = self.shape
        s = _sample(
            engine, img, ref.origin_x_px - self.fu, ref.origin_y_px - self.fv, cols, rows, self.m
        ).ravel()
        design = np.stack([s, np.ones_like(s)], axis=1) / self.sigma[:, None]
        lin = solve_least_squares(
            design,
            ref.samples.ravel() / self.sigma,
            _LINEAR_QUANTITY,
            _LINEAR_ACQUIRE,
            ["flux", "background"],
        ).coef
        return s * lin[0] + lin[1], lin

    def residual(self, optics, params, free_pixel) -> np.ndarray:
        """Normalised residual (model - data) / sigma, flattened."""
        return (self.model(optics, params, free_pixel)[0] - self.reference.samples.ravel()) / (
            self.sigma
        )

    def solve(self, optics: PupilOptics, p0: np.ndarray, free_pixel: tuple[str, ...]):
        n_z = len(optics.noll)
        lo_pixel, hi_pixel = ([PIXEL_BOUNDS[k][i] for k in free_pixel] for i in (0, 1))
        lower = np.r_[np.full(n_z, -3.0), 0.05, -2.0, -2.0, lo_pixel]
        upper = np.r_[np.full(n_z, 3.0), 1.0, 2.0, 2.0, hi_pixel]
        p0 = np.clip(p0, lower, upper)
        return least_squares(
            lambda p: self.residual(optics, p, free_pixel),
            p0,
            bounds=(lower, upper),
            x_scale="jac",
            xtol=1e-10,
            ftol=1e-12,
            diff_step=1e-4,
        )


def _params(model: PupilModel, free_pixel: tuple[str, ...]) -> np.ndarray:
    return np.r_[model.parameter_vector(), [getattr(model.optics, k) for k in free_pixel]]


def _to_model(fit: _Fit, optics, params, free_pixel, rms_peak: float) -> PupilModel:
    n_z = len(optics.noll)
    optics = replace(optics, **dict(zip(free_pixel, map(float, params[n_z + 3 :]), strict=True)))
    _, lin = fit.model(optics, params[: n_z + 3], ())
    return PupilModel.from_parameters(
        optics, params, lin, rms_peak, {"fitted_by": "epsf_order (noise-weighted)"}
    )


def select_model_order(
    reference: ReferenceEpsf,
    base: PupilModel,
    variance: np.ndarray,
    candidates_noll: tuple[int, ...] = CANDIDATE_NOLL,
    candidates_pixel: tuple[tuple[str, ...], ...] = CANDIDATE_PIXEL,
    max_rounds: int = 10,
    noise_present: float = 1.0,
) -> OrderSelection:
    """Grow the pupil model's order until its chi2/dof reaches the noise (module docstring).

    Parameters
    ----------
    reference : ReferenceEpsf
        The reference ePSF.
    base : PupilModel
        A model fitted to `reference`, the start.
    variance : array, shape of the reference's samples
        Variance of each sample (`reference_variance`).
    candidates_noll, candidates_pixel : tuples
        Zernike terms (Noll index) and pixel-response term groups that may be added.
    max_rounds : int
        Most growth rounds.
    noise_present : float
        As in `noise_reached`.

    Returns
    -------
    OrderSelection
        The grown model, its chi2 and dof against the noise, the residual maps and the steps.
    """
    sigma = np.sqrt(np.maximum(variance, np.finfo(float).tiny))
    data = reference.samples.ravel()
    n = data.size
    free = free_pixel_terms(base.optics)
    optics = base.optics
    fit = _Fit(reference, sigma)
    sol = fit.solve(optics, _params(base, free), free)

    def stats(sol, optics, free):
        k = len(optics.noll) + 3 + len(free) + 2
        chi2 = float(2.0 * sol.cost)
        return chi2, n - k, chi2 + k * math.log(n)

    chi2, dof, bic = stats(sol, optics, free)
    steps = [OrderStep(None, chi2, dof, bic)]
    noll_left = [j for j in candidates_noll if j not in optics.noll]
    pixel_left = [g for g in candidates_pixel if not set(g) & set(free)]
    dropped: dict[str, str] = {}
    for _ in range(max_rounds):
        if noise_reached(chi2 / max(dof, 1), dof, noise_present) or not (noll_left or pixel_left):
            break
        accepted = None
        ranked, undetermined = _ranked_candidates(fit, optics, sol, free, noll_left, pixel_left)
        dropped.update(undetermined)
        for name, new_optics, new_free, p0 in ranked[:TRIALS_PER_ROUND]:
            trial = fit.solve(new_optics, p0, new_free)
            t_chi2, t_dof, t_bic = stats(trial, new_optics, new_free)
            if t_bic < bic:
                accepted = name, new_optics, new_free, trial
                break
        if accepted is None:
            break
        name, new_optics, new_free, trial = accepted
        optics, free, sol = new_optics, new_free, trial
        chi2, dof, bic = t_chi2, t_dof, t_bic
        steps.append(OrderStep(name, chi2, dof, bic))
        dropped.pop(name, None)
        noll_left = [j for j in noll_left if f"noll {j}" != name]
        pixel_left = [g for g in pixel_left if "+".join(g) != name]
    resid_sigma = -sol.fun.reshape(reference.samples.shape)  # data - model, in sigma
    residual = resid_sigma * sigma
    model = _to_model(fit, optics, sol.x, free, float(np.sqrt(np.mean(residual**2)) / data.max()))
    dropped_terms = [{"term": k, "reason": v} for k, v in dropped.items()]
    return OrderSelection(
        model, chi2, dof, residual, resid_sigma, steps, noise_present, dropped_terms
    )


def _ranked_candidates(fit, optics, sol, free, noll_left, pixel_left) -> tuple[list, dict]:
    """Candidates ``(name, optics, free pixel terms, start)`` by the chi2 drop that the
    linearised fit predicts (the current Jacobian plus the candidate's column(s) by finite
    differences at 0), largest first; those predicted to drop nothing are left out, and those
    the linearised fit cannot determine (`solve_least_squares`) are returned apart as
    ``{name: reason}``."""
    r = sol.fun
    jac = sol.jac
    n_z = len(optics.noll)
    h = 1e-3
    ranked, undetermined = [], {}
    options = [("noll", (j,)) for j in noll_left] + [("pixel", g) for g in pixel_left]
    for kind, terms in options:
        if kind == "noll":
            new_optics = replace(optics, noll=optics.noll + terms)
            new_free = free
            base_p = np.r_[sol.x[:n_z], 0.0, sol.x[n_z:]]
            cols = [n_z]
        else:
            new_optics = optics
            new_free = free + terms
            base_p = np.r_[sol.x, np.zeros(len(terms))]
            cols = list(range(len(sol.x), len(base_p)))
        extra = []
        for c in cols:
            p = base_p.copy()
            p[c] += h
            extra.append((fit.residual(new_optics, p, new_free) - r) / h)
        # the fit's Jacobian is for the current parameters: the new column(s) join it
        a = np.column_stack([jac, *extra])
        name = f"noll {terms[0]}" if kind == "noll" else "+".join(terms)
        try:
            step = solve_least_squares(
                a, -r, f"the pupil model with {name} added", "the term is not seen by the data"
            ).coef
        except AnalysisError as exc:
            undetermined[name] = str(exc)
            continue
        drop = float(r @ r - np.sum((r + a @ step) ** 2))
        if drop > 0.0:
            p0 = base_p.copy()
            p0[cols] += step[jac.shape[1] :]
            ranked.append((drop, (name, new_optics, new_free, p0)))
    ranked.sort(key=lambda t: -t[0])
    return [c for _, c in ranked], undetermined
