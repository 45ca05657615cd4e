"""The choice among camera models by k-fold hold-out (`select_model`), its tie rule, and the
model-selection spread of the equally good models."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.analysis.camera_fit import as_nominal_directions, fit_camera_model
from station.analysis.camera_models import CameraModelFit, FitFailed, SensorGeometry
from station.analysis.camera_prior import MountingPrior
from station.errors import AnalysisError


@dataclass(frozen=True)
class ModelScore:
    """One row of a model-selection table (RMS per coordinate, px)."""

    label: str
    name: str
    options: dict[str, Any]
    n_params: int
    train_rms_px: float
    heldout_rms_px: float
    fixed_parameters: dict[str, str] = field(default_factory=dict)
    n_values: int = 0  # residual values behind heldout_rms_px (2 per point)
    focal_mm: float = float("nan")  # of the fit to all points
    principal_point_px: tuple[float, float] = (float("nan"), float("nan"))
    misalignment_deg: tuple[float, float, float] = (float("nan"),) * 3
    focal_sigma_mm: float = float("nan")  # fit standard errors of the fit to all points
    principal_point_sigma_px: tuple[float, float] = (float("nan"), float("nan"))

    @property
    def heldout_sigma_px(self) -> float:
        """Standard uncertainty of `heldout_rms_px` from its finite sample: ``rms / sqrt(2 n)``
        for n values (the RMS of n normal values scatters by that much)."""
        return self.heldout_rms_px / np.sqrt(2.0 * max(self.n_values, 1))


@dataclass(frozen=True)
class ModelSelection:
    """Held-out scores of every candidate that could be fitted and the pick (`select_model`);
    `dropped`: ``{label: reason}`` of the candidates that could not."""

    scores: list[ModelScore]
    best_label: str
    dropped: dict[str, str] = field(default_factory=dict)
    tie: dict[str, Any] = field(default_factory=dict)  # `select_model`'s tie, see `tie_record`

    @property
    def best(self) -> ModelScore:
        return next(s for s in self.scores if s.label == self.best_label)

    def equally_good(self, label: str | None = None) -> list[ModelScore]:
        """Candidates whose held-out RMS is within `EQUALLY_GOOD_SIGMAS` standard uncertainties
        (`ModelScore.heldout_sigma_px`, of the best) of the best one and of the same kind as
        `label` (with a residual spline or without: a spline's split is its parametric model's,
        and a parametric pick is compared with parametric models); `label` (the model used) is
        always among them.

        Parameters
        ----------
        label : str or None
            The model used; None: the best.

        Returns
        -------
        list of ModelScore
            The equally good candidates, in the order of `scores`.
        """
        best = self.best
        limit = best.heldout_rms_px + EQUALLY_GOOD_SIGMAS * best.heldout_sigma_px
        kind = bool(
            next(s for s in self.scores if s.label == (label or best.label)).options.get(
                "residual_spline"
            )
        )
        return [
            s
            for s in self.scores
            if (s.heldout_rms_px <= limit and bool(s.options.get("residual_spline")) == kind)
            or s.label == label
        ]

    def spread(self, label: str) -> dict[str, Any]:
        """Model-selection spread about candidate `label`, per coordinate, and the labels
        compared: the largest difference of the focal length (mm), principal point (px) and
        misalignment (deg) of the equally good models from those of `label`, and, for the
        focal length and principal point, the largest difference beyond what the noise makes of
        it (``*_beyond_noise``).

        Two models fitted to the same points differ by noise alone with a variance of at least
        ``|sigma_a**2 - sigma_b**2|`` (the difference of their fit variances; equality for nested
        models when the smaller one holds, as in Hausman's test). So the part of a difference d
        that the noise does not explain is ``sqrt(max(d**2 - |sigma_a**2 - sigma_b**2|, 0))``: an
        estimate of the bias between the two models, 0 where they agree within their noise.

        Parameters
        ----------
        label : str
            The candidate the spread is taken about (the model used).

        Returns
        -------
        dict
            ``model``, ``models`` (the equally good labels), ``focal_mm`` (mm),
            ``principal_point_px`` [2] (px), ``misalignment_deg`` [3] (deg), and
            ``focal_mm_beyond_noise`` (mm), ``principal_point_px_beyond_noise`` [2] (px); all 0
            where only `label` is equally good.
        """
        ref = next(s for s in self.scores if s.label == label)
        group = self.equally_good(label)

        def values(key: str, scores) -> np.ndarray:
            return np.array([np.atleast_1d(getattr(s, key)) for s in scores], dtype=float)

        def largest(key: str) -> list[float]:
            return np.max(np.abs(values(key, group) - values(key, [ref])), axis=0).tolist()

        def beyond_noise(key: str, sigma_key: str) -> list[float]:
            d2 = (values(key, group) - values(key, [ref])) ** 2
            noise_var = np.abs(values(sigma_key, group) ** 2 - values(sigma_key, [ref]) ** 2)
            excess = np.where(np.isfinite(noise_var), d2 - noise_var, d2)
            return np.sqrt(np.max(np.maximum(excess, 0.0), axis=0)).tolist()

        return {
            "model": label,
            "models": [s.label for s in group],
            "focal_mm": largest("focal_mm")[0],
            "principal_point_px": largest("principal_point_px"),
            "misalignment_deg": largest("misalignment_deg"),
            "focal_mm_beyond_noise": beyond_noise("focal_mm", "focal_sigma_mm")[0],
            "principal_point_px_beyond_noise": beyond_noise(
                "principal_point_px", "principal_point_sigma_px"
            ),
        }

    def table(self) -> list[dict[str, Any]]:
        """The model-selection table, one row per scored candidate.

        Returns
        -------
        list of dict
            ``model`` (label), ``n_params``, ``train_rms_px`` and ``heldout_rms_px`` (px per
            coordinate).
        """
        return [
            {
                "model": s.label,
                "n_params": s.n_params,
                "train_rms_px": s.train_rms_px,
                "heldout_rms_px": s.heldout_rms_px,
            }
            for s in self.scores
        ]


DEFAULT_CANDIDATES: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("pinhole", "pinhole", {}),
    ("brown", "brown", {}),
    ("polynomial3", "polynomial", {"order": 3}),
    ("polynomial3r5", "polynomial", {"order": 3, "radial_order": 5}),
    ("polynomial4", "polynomial", {"order": 4}),
    ("polynomial5", "polynomial", {"order": 5}),
    ("zernike", "zernike", {}),
    ("partition", "partition", {}),
    # the spline on the parametric model with the fewest terms: its covariance, scaled by its
    # own residual variance, counts the misfit that the spline then holds (docs/results.md)
    ("brown+spline", "brown", {"residual_spline": True}),
)
EQUALLY_GOOD_SIGMAS = 2.0  # hold-out RMS within this many of its standard uncertainties: a tie


def select_model(
    references: Any,
    pixels: np.ndarray,
    sensor: SensorGeometry,
    candidates: Sequence[tuple[str, str, dict[str, Any]]] = DEFAULT_CANDIDATES,
    folds: int = 5,
    seed: int = 0,
    fit_misalignment: bool = True,
    mounting_prior: MountingPrior | None = None,
) -> ModelSelection:
    """K-fold cross-validation of camera models and the pick.

    The pick has the fewest parameters among the candidates without ``radial_order`` whose
    held-out RMS ties with the lowest (`_simplest_of_the_tie`: within `EQUALLY_GOOD_SIGMAS` of
    its standard uncertainty), or is that model plus higher radial terms if they tie
    (`_with_radial_terms`): a radial extension (polynomial3r5) never competes on its own, so a
    lens that brown describes keeps brown. A candidate with ``residual_spline`` replaces that
    pick only if it beats it beyond a tie (`_with_residual_spline`). `ModelSelection.tie`
    records the tie (`TIE_RULE`).

    Parameters
    ----------
    references : array [n, 3] or sequence of dict
        Nominal directions or stage poses, as `fit_camera_model` takes them.
    pixels : array [n, 2]
        Measured centroids (x, y) in px.
    sensor : SensorGeometry
        Pixel pitch, array size and nominal focal length.
    candidates : sequence of (str, str, dict)
        (label, model name, options) triples.
    folds : int
        Number of folds (2 to n); folds are a random split keyed by `seed`.
    seed : int
        Seed of the split.
    fit_misalignment : bool
        Fit the mounting rotation in every fit.
    mounting_prior : MountingPrior or None
        Used by every fit.

    Returns
    -------
    ModelSelection
        The held-out RMS (per coordinate over all points, each predicted by the fit without its
        fold, px) of every candidate, the pick and the tie. A candidate whose fit fails on any
        fold or on all points is dropped with the reason; raises `AnalysisError` only if every
        candidate is dropped.
    """
    s_nom = as_nominal_directions(references)
    pixels = np.atleast_2d(np.asarray(pixels, dtype=float))
    if folds < 2 or folds > len(s_nom):
        raise AnalysisError(f"folds must be between 2 and the number of points; got {folds}.")
    fold_of = np.random.default_rng(seed).permutation(len(s_nom)) % folds
    fit_args = dict(sensor=sensor, fit_misalignment=fit_misalignment, mounting_prior=mounting_prior)
    scores, dropped = [], {}
    for label, name, opts in candidates:
        try:
            scores.append(_scored(label, name, opts, s_nom, pixels, fold_of, fit_args))
        except FitFailed as error:
            dropped[label] = str(error)
    if not scores:
        reasons = "; ".join(f"{label}: {reason}" for label, reason in dropped.items())
        raise AnalysisError(f"no camera model could be fitted ({reasons}).")
    chosen, tie = _pick(scores)
    return ModelSelection(scores, chosen.label, dropped, tie)


def _scored(label, name, opts, s_nom, pixels, fold_of, fit_args) -> ModelScore:
    """The `ModelScore` of one candidate: each fold predicted by the fit without it, then the fit
    to all points (`FitFailed` from any of them)."""
    heldout = np.empty_like(pixels)
    n_params = 0
    for k in range(int(fold_of.max()) + 1):
        train, test = fold_of != k, fold_of == k
        fit = fit_camera_model(name, s_nom[train], pixels[train], **fit_args, **opts)
        heldout[test] = fit.project_nominal(s_nom[test]) - pixels[test]
        n_params = len(fit.param_names) + (0 if fit.correction is None else fit.correction.n_params)
    full = fit_camera_model(name, s_nom, pixels, **fit_args, **opts)
    return ModelScore(
        label,
        name,
        dict(opts),
        n_params,
        full.rms_px,
        float(np.sqrt(np.mean(heldout**2))),
        dict(full.fixed_parameters),
        heldout.size,
        full.focal_mm,
        tuple(full.principal_point_px.tolist()),
        tuple(full.misalignment_deg.tolist()),
        full.focal_sigma_mm,
        tuple(full.principal_point_sigma_px.tolist()),
    )


def _pick(scores: list[ModelScore]) -> tuple[ModelScore, dict[str, Any]]:
    """The chosen candidate and the record of its tie (`TIE_RULE`): a candidate with
    radial_order extends its base model and is picked only as that extension; one with a
    residual spline only if it beats the parametric pick beyond a tie."""
    parametric = [s for s in scores if not s.options.get("residual_spline")] or scores
    plain = [s for s in parametric if not s.options.get("radial_order")] or parametric
    simplest, tie = _simplest_of_the_tie(plain)
    best = _with_radial_terms(simplest, parametric)
    chosen = _with_residual_spline(best, scores)
    tie["chosen"] = chosen.label
    return chosen, tie


TIE_RULE = (
    "among the candidates without radial extension or residual spline whose hold-out RMS is "
    "within EQUALLY_GOOD_SIGMAS standard uncertainties (rms / sqrt(2 n)) of the lowest, the one "
    "with the fewest parameters (then the lower hold-out); a radial extension of it that ties "
    "replaces it (f unbiased on f-theta lenses); a residual spline replaces that only if it "
    "beats it beyond a tie"
)


def _simplest_of_the_tie(plain: list[ModelScore]) -> tuple[ModelScore, dict[str, Any]]:
    """The candidate with the fewest parameters among those whose held-out RMS ties with the
    lowest (within `EQUALLY_GOOD_SIGMAS` of its `ModelScore.heldout_sigma_px`), the lower
    held-out RMS breaking a tie of parameter counts; and the record of that tie: the rule, the
    lowest candidate, the limit (px) and the tied labels, lowest hold-out first."""
    lowest = min(plain, key=lambda s: s.heldout_rms_px)
    limit = lowest.heldout_rms_px + EQUALLY_GOOD_SIGMAS * lowest.heldout_sigma_px
    tied = sorted((s for s in plain if s.heldout_rms_px <= limit), key=lambda s: s.heldout_rms_px)
    simplest = min(tied, key=lambda s: (s.n_params, s.heldout_rms_px))
    record = {
        "rule": TIE_RULE,
        "equally_good_sigmas": EQUALLY_GOOD_SIGMAS,
        "lowest_holdout": lowest.label,
        "lowest_holdout_rms_px": lowest.heldout_rms_px,
        "lowest_holdout_sigma_px": lowest.heldout_sigma_px,
        "tie_limit_px": limit,
        "tied": [s.label for s in tied],
        "simplest_of_the_tie": simplest.label,
    }
    return simplest, record


def _with_residual_spline(best: ModelScore, scores: list[ModelScore]) -> ModelScore:
    """`best` (a parametric pick), or the candidate with a residual spline of lowest held-out RMS
    if that is below `best`'s by more than a tie (`EQUALLY_GOOD_SIGMAS` of
    `ModelScore.heldout_sigma_px`): a spline that only follows the noise of a lens the parametric
    model describes never displaces it (sim-he2011 keeps brown)."""
    limit = best.heldout_rms_px - EQUALLY_GOOD_SIGMAS * best.heldout_sigma_px
    splines = [s for s in scores if s.options.get("residual_spline") and s.heldout_rms_px < limit]
    return min(splines, key=lambda s: s.heldout_rms_px, default=best)


def _with_radial_terms(best: ModelScore, scores: list[ModelScore]) -> ModelScore:
    """`best`, or the candidate that is `best` plus higher radial fields (same model and options
    but a larger ``radial_order``; the largest such) if its held-out RMS ties with it (within
    `EQUALLY_GOOD_SIGMAS` of `ModelScore.heldout_sigma_px`). The hold-out cannot tell them apart
    when the missing radial term is small, yet the focal length takes it (-0.55 um for the
    f-theta term on sim-lens-ftheta, docs/results.md): the richer model keeps f unbiased."""
    limit = best.heldout_rms_px + EQUALLY_GOOD_SIGMAS * best.heldout_sigma_px

    def base(score: ModelScore) -> dict[str, Any]:
        return {k: v for k, v in score.options.items() if k != "radial_order"}

    richer = [
        s
        for s in scores
        if s.name == best.name
        and base(s) == base(best)
        and s.options.get("radial_order", 0) > best.options.get("radial_order", 0)
        and s.heldout_rms_px <= limit
    ]
    return max(richer, key=lambda s: s.options["radial_order"], default=best)


def fit_selected_model(
    selection: ModelSelection,
    label: str,
    references: Any,
    pixels: np.ndarray,
    sensor: SensorGeometry,
    **fit_args: Any,
) -> CameraModelFit:
    """Fit of candidate `label` of `selection` (or of a model name not among the candidates)
    to all points.

    Parameters
    ----------
    selection : ModelSelection
        The candidates scored by `select_model`.
    label : str
        A candidate's label, or a model name (fitted with its default options).
    references, pixels, sensor
        As `fit_camera_model` takes them ([n, 3] directions or poses, [n, 2] px).
    **fit_args
        Further keyword arguments of `fit_camera_model` (e.g. ``mounting_prior``).

    Returns
    -------
    CameraModelFit
        The fit; a dropped candidate or a failed fit raises `AnalysisError` naming the model and
        the reason.
    """
    others = ", ".join(s.label for s in selection.scores)
    advice = f"choose another model with -p model=... (fitted: {others}) or -p model=auto"
    if label in selection.dropped:
        raise AnalysisError(
            f"camera model {label!r} cannot be fitted to this run: "
            f"{selection.dropped[label]} To go on, {advice}."
        )
    chosen = next((s for s in selection.scores if s.label == label), None)
    name, options = (chosen.name, chosen.options) if chosen else (label, {})
    try:
        return fit_camera_model(name, references, pixels, sensor, **fit_args, **options)
    except FitFailed as error:
        raise AnalysisError(
            f"camera model {label!r} cannot be fitted to this run: {error} To go on, {advice}."
        ) from error
