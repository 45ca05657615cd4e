"""S-curve analysis: systematic centroid error against the commanded spot displacement.

The procedure only knows the commanded moves. Measured centroids relate to them by an
unknown constant offset and, unless the config fixes them, an unknown stage-to-detector
rotation and scale (a 2 x 2 matrix). The fit estimates that linear part *jointly with
periodic terms of the pixel period* (harmonics of the sub-pixel phase), so the linear
part cannot absorb the S-curve. The systematic error is then

    error = measured - (offset + A @ commanded)

which still holds the periodic S-curve: that is what is reported.

Statistics (px): RMS about the mean, peak-to-valley, and the random error (single-frame
scatter about each position's mean, pooled over positions).
Arrays: positions `[n, 2]` as (x, y); frames `[n, n_frames, 2]`.

Harmonic k of an axis is fitted only where the scan resolves it (at least 2k + 1 distinct
sub-pixel phases on that axis); the others are dropped and listed with the reason
(``ScurveFit.dropped_terms``), so the linear solve is always determined.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from station.analysis.linear_solve import require_small, solve_least_squares
from station.errors import AnalysisError

PHASE_TOLERANCE_PX = 1e-3  # commanded positions (phases) closer than this count as one


@dataclass(frozen=True)
class ScurveStats:
    """Per-axis error statistics in px."""

    rms_x_px: float
    rms_y_px: float
    pv_x_px: float
    pv_y_px: float
    random_x_px: float
    random_y_px: float

    def to_dict(self) -> dict[str, float]:
        """JSON-ready form.

        Returns
        -------
        dict of str to float
            The six fields by name (px); random errors nan without repeated frames.
        """
        return asdict(self)


@dataclass(frozen=True)
class ScurveFit:
    """Result of `fit_scurve`: the linear stage-to-detector part and the errors."""

    offset_px: np.ndarray  # (2,)
    matrix: np.ndarray  # (2, 2): measured = offset + matrix @ commanded
    errors_px: np.ndarray  # (n, 2) systematic error per position
    stats: ScurveStats
    dropped_terms: tuple[dict[str, str], ...] = ()  # harmonics the scan cannot resolve, why

    @property
    def rotation_deg(self) -> float:
        return float(
            np.degrees(
                np.arctan2(
                    self.matrix[1, 0] - self.matrix[0, 1], self.matrix[0, 0] + self.matrix[1, 1]
                )
            )
        )

    @property
    def scale(self) -> float:
        return float(np.sqrt(abs(np.linalg.det(self.matrix))))


def pooled_random_px(frames_px: np.ndarray) -> np.ndarray:
    """The single-frame random error pooled over positions: the root mean of each position's
    frame variance (``ddof = 1``).

    Parameters
    ----------
    frames_px : array [n, f, 2]
        Single-frame centroids (x, y) at n positions, f >= 2 frames each (px).

    Returns
    -------
    array [2]
        The random error per axis (x, y) (px).
    """
    frames_px = np.asarray(frames_px, dtype=float)
    return np.sqrt(np.mean(np.var(frames_px, axis=1, ddof=1), axis=0))


def error_stats(errors_px: np.ndarray, frames_px: np.ndarray | None = None) -> ScurveStats:
    """Statistics of systematic errors `[n, 2]` and of single-frame centroids `[n, f, 2]`.

    Parameters
    ----------
    errors_px : array [n, 2]
        Systematic error per position ``(x, y)`` (px).
    frames_px : array [n, f, 2] or None
        Single-frame centroids per position (px); None or f = 1: no random error.

    Returns
    -------
    ScurveStats
        RMS about the mean and peak-to-valley of the errors, and the random error (single-frame
        scatter pooled over positions; nan without frames), per axis (px).
    """
    errors_px = np.asarray(errors_px, dtype=float)
    centred = errors_px - errors_px.mean(axis=0)
    rms = np.sqrt(np.mean(centred**2, axis=0))
    pv = errors_px.max(axis=0) - errors_px.min(axis=0)
    random = np.array([np.nan, np.nan])
    if frames_px is not None and np.asarray(frames_px).shape[1] > 1:
        random = pooled_random_px(frames_px)
    return ScurveStats(
        rms_x_px=float(rms[0]),
        rms_y_px=float(rms[1]),
        pv_x_px=float(pv[0]),
        pv_y_px=float(pv[1]),
        random_x_px=float(random[0]),
        random_y_px=float(random[1]),
    )


def _harmonics(phase_px: np.ndarray, kept: list[list[int]]) -> tuple[np.ndarray, list[str]]:
    """Design columns sin/cos(2 pi k p) of each column of `phase_px` [n, 2] for the harmonics
    ``kept[axis]``, ordered by k then axis, and their names."""
    columns, names = [], []
    for k in range(1, max((max(h, default=0) for h in kept), default=0) + 1):
        for axis in range(phase_px.shape[1]):
            if k not in kept[axis]:
                continue
            angle = 2 * np.pi * k * phase_px[:, axis]
            columns += [np.sin(angle), np.cos(angle)]
            names += [f"sin{k}_{'xy'[axis]}", f"cos{k}_{'xy'[axis]}"]
    design = np.stack(columns, axis=1) if columns else np.zeros((len(phase_px), 0))
    return design, names


def distinct_count(values_px: np.ndarray, period_px: float | None = None) -> int:
    """Number of distinct values (px) at `PHASE_TOLERANCE_PX`; with `period_px`, of the values
    modulo the period (a phase and the same phase one period on count once).

    Parameters
    ----------
    values_px : array, any shape
        Positions (px).
    period_px : float or None
        Count phases modulo this period (px); None: plain values.

    Returns
    -------
    int
        The number of distinct values (0 for none).
    """
    v = np.asarray(values_px, dtype=float).ravel()
    if period_px is not None:
        v = np.mod(v, period_px)
    v = np.sort(v)
    if not v.size:
        return 0
    count = 1 + int(np.sum(np.diff(v) > PHASE_TOLERANCE_PX))
    if period_px is not None and count > 1 and v[0] + period_px - v[-1] <= PHASE_TOLERANCE_PX:
        count -= 1  # the first and last values are the same phase across the wrap
    return count


def resolvable_harmonics(
    commanded_px: np.ndarray,
    n_harmonics: int,
    scale_fitted: bool,
    matrix: np.ndarray | None = None,
) -> tuple[list[list[int]], list[dict[str, str]]]:
    """The pixel-period harmonics the scan can resolve, per axis, and the dropped ones.

    Phases are those of ``commanded_px @ matrix.T`` (the current mapping; default identity):
    a fitted rotation or scale spreads the phases of a grid whose nominal phases repeat.

    Harmonic k of an axis needs at least 2k + 1 distinct phases (modulo 1 px) on that axis (the
    constant and k sines and cosines), and when the stage scale is fitted 2k + 2 distinct
    positions (points of distinct commanded position or phase on that axis: the linear term
    takes one more). Harmonic k is kept only with every lower one.

    Parameters
    ----------
    commanded_px : array [n, 2]
        Commanded spot positions (px).
    n_harmonics : int
        Harmonics wanted per axis.
    scale_fitted : bool
        Whether the stage scale is fitted (one more position per harmonic).
    matrix : array [2, 2] or None
        Current stage-to-detector mapping; None: identity.

    Returns
    -------
    kept : list of 2 lists of int
        The harmonics k kept on x and on y.
    dropped : list of dict
        ``{"term", "reason"}`` of each harmonic dropped.
    """
    kept: list[list[int]] = [[], []]
    dropped: list[dict[str, str]] = []
    mapped = commanded_px if matrix is None else commanded_px @ np.asarray(matrix, float).T
    for axis, label in enumerate("xy"):
        phases = distinct_count(mapped[:, axis], 1.0)
        # the axis's columns (constant, scale, harmonics) live on its (position, phase) points
        pairs = np.column_stack([commanded_px[:, axis], mapped[:, axis]])
        positions = len(np.unique(np.round(pairs / PHASE_TOLERANCE_PX), axis=0))
        for k in range(1, n_harmonics + 1):
            short = phases < 2 * k + 1 or (scale_fitted and positions < 2 * k + 2)
            if short or (k > 1 and k - 1 not in kept[axis]):
                need = f"at least {2 * k + 1} distinct phases"
                if scale_fitted:
                    need += f" and {2 * k + 2} distinct positions (the scale is fitted)"
                dropped.append(
                    {
                        "term": f"harmonic {k} on {label}",
                        "reason": (
                            f"the scan has {phases} distinct sub-pixel phases and {positions} "
                            f"distinct positions on {label}; harmonic {k} needs {need}"
                        ),
                    }
                )
            else:
                kept[axis].append(k)
    return kept, dropped


def fit_scurve(
    commanded_px: np.ndarray,
    measured_px: np.ndarray,
    frames_px: np.ndarray | None = None,
    fixed_matrix: np.ndarray | None = None,
    n_harmonics: int = 3,
    iterations: int = 3,
) -> ScurveFit:
    """Fit offset (+ matrix unless `fixed_matrix`) jointly with pixel-period harmonics.

    A harmonic the scan cannot resolve (`resolvable_harmonics`, at each iteration's mapping) is
    left out and listed in ``dropped_terms`` (those of the last iteration); every solve is
    checked determined (`solve_least_squares`), and an error above `ERROR_LIMIT_PX` or not
    finite is an `AnalysisError` (the sanity guard).

    Parameters
    ----------
    commanded_px : array [n, 2]
        Commanded spot displacements (px, detector axes, nominal mapping).
    measured_px : array [n, 2]
        Mean measured centroids (px).
    frames_px : array [n, f, 2] or None
        Single-frame centroids (px), for the random-error statistics.
    fixed_matrix : array [2, 2] or None
        Hold the stage-to-detector matrix (``measured = offset + matrix @ commanded``) fixed.
    n_harmonics, iterations : int
        Pixel-period harmonics per axis; refits of them at the updated mapping.

    Returns
    -------
    ScurveFit
        Offset (2,) px, matrix [2, 2], systematic errors [n, 2] px, their statistics and the
        dropped terms.
    """
    commanded_px = np.asarray(commanded_px, dtype=float)
    measured_px = np.asarray(measured_px, dtype=float)
    n = len(commanded_px)
    if fixed_matrix is None:
        for axis, label in enumerate("xy"):
            if distinct_count(commanded_px[:, axis]) < 2:
                raise AnalysisError(
                    f"the S-curve fit needs at least 2 distinct positions on {label} to fit the "
                    f"stage scale: scan a grid, or state [stage.axes] rotation_deg and scale"
                )
    n_linear = 1 if fixed_matrix is not None else 3
    require_small("S-curve: measured centroid", measured_px, np.inf, "check the scan's windows")
    matrix = np.eye(2) if fixed_matrix is None else np.asarray(fixed_matrix, dtype=float)
    offset = (measured_px - commanded_px @ matrix.T).mean(axis=0)
    linear_names = ["offset"] + ([] if fixed_matrix is not None else ["scale_x", "scale_y"])
    for _ in range(iterations):
        # the phases of the current mapping decide which harmonics they resolve
        kept, dropped = resolvable_harmonics(
            commanded_px, n_harmonics, fixed_matrix is None, matrix
        )
        n_unknown = n_linear + 2 * sum(len(h) for h in kept)
        if n < n_unknown + 2:
            raise AnalysisError(
                f"S-curve fit needs at least {n_unknown + 2} positions, got {n}: scan a larger grid"
            )
        phase = offset + commanded_px @ matrix.T
        periodic, names = _harmonics(phase, kept)
        if fixed_matrix is None:
            design = np.column_stack([np.ones(n), commanded_px, periodic])
            target = measured_px
        else:
            design = np.column_stack([np.ones(n), periodic])
            target = measured_px - commanded_px @ matrix.T
        coef = solve_least_squares(
            design,
            target,
            "the S-curve fit (offset, stage mapping and pixel-period harmonics)",
            "scan more distinct sub-pixel positions on each axis",
            linear_names + names,
        ).coef
        offset = coef[0].copy()
        if fixed_matrix is None:
            matrix = coef[1:3].T.copy()
    errors = measured_px - (offset + commanded_px @ matrix.T)
    require_small("S-curve error (measured minus the fitted mapping)", errors)
    return ScurveFit(offset, matrix, errors, error_stats(errors, frames_px), tuple(dropped))


@dataclass(frozen=True)
class PhaseScurve:
    """The S-curve at sub-pixel phase nodes, each the mean of several visits (fresh moves to
    positions of that phase on different pixels); all in px, per axis (x, y).

    `errors_px [m, 2]`: mean error of each node's visits; `sigma_px [m, 2]`: its standard
    error (visit scatter / sqrt(visits)); `visit_scatter_px (2,)`: scatter of one visit about
    its node's mean, pooled over nodes (stage error + the mean's noise + any error that
    depends on the pixel rather than the phase). `rms_px`: RMS of the node errors about their
    mean; `rms_debiased_px`: the same with the nodes' own variance removed (the S-curve's
    RMS as if each node were known exactly; 0 where the noise explains all of it).
    """

    phase_px: np.ndarray
    errors_px: np.ndarray
    sigma_px: np.ndarray
    visits: np.ndarray
    visit_scatter_px: np.ndarray
    visit_scatter_dof: int
    rms_px: np.ndarray
    rms_debiased_px: np.ndarray
    pv_px: np.ndarray


def phase_scurve(node: np.ndarray, phase_px: np.ndarray, errors_px: np.ndarray) -> PhaseScurve:
    """Average per-visit errors `[n, 2]` over the visits of each node (`node [n]` integer
    labels, `phase_px [n, 2]` each visit's node phase); every node needs >= 2 visits.

    Parameters
    ----------
    node : array [n]
        Integer node label of each visit.
    phase_px : array [n, 2]
        The node's sub-pixel phase ``(x, y)`` of each visit (px).
    errors_px : array [n, 2]
        Per-visit error (px).

    Returns
    -------
    PhaseScurve
        Per node [m]: phase, mean error and its standard error, visits (px); the pooled visit
        scatter and its dof; RMS (plain and debiased for the nodes' own noise) and peak-to-valley
        per axis (px).

    Raises
    ------
    AnalysisError
        A node has fewer than 2 visits.
    """
    node = np.asarray(node)
    errors_px = np.asarray(errors_px, dtype=float)
    labels, inverse, visits = np.unique(node, return_inverse=True, return_counts=True)
    if visits.min() < 2:
        raise AnalysisError(
            "a phase S-curve needs at least 2 visits of every phase node; scan more pixels"
        )
    m = len(labels)
    sums = np.zeros((m, 2))
    np.add.at(sums, inverse, errors_px)
    means = sums / visits[:, None]
    resid = errors_px - means[inverse]
    sq = np.zeros((m, 2))
    np.add.at(sq, inverse, resid**2)
    var_visit = sq / (visits - 1)[:, None]
    pooled = np.sqrt(sq.sum(axis=0) / (len(node) - m))
    sigma = np.sqrt(var_visit / visits[:, None])
    phases = np.zeros((m, 2))
    phases[inverse] = np.asarray(phase_px, dtype=float)
    centred = means - means.mean(axis=0)
    rms = np.sqrt(np.mean(centred**2, axis=0))
    # E[rms^2] = true rms^2 + (1 - 1/m) mean(sigma^2): remove the nodes' own variance
    excess = rms**2 - (1 - 1 / m) * np.mean(sigma**2, axis=0)
    return PhaseScurve(
        phase_px=phases,
        errors_px=means,
        sigma_px=sigma,
        visits=visits,
        visit_scatter_px=pooled,
        visit_scatter_dof=int(len(node) - m),
        rms_px=rms,
        rms_debiased_px=np.sqrt(np.maximum(excess, 0.0)),
        pv_px=means.max(axis=0) - means.min(axis=0),
    )


def scatter_budget(curve: PhaseScurve, stage_px: float | None, noise_px: np.ndarray) -> dict:
    """Split one visit's scatter about its node mean (px, per axis) into what the stated stage
    accuracy `stage_px` (None: not stated) and the mean's noise `noise_px` (single-frame
    random error / sqrt(frames)) explain, and the rest (an error that depends on the pixel
    rather than the phase, a steep S-curve, which moves the centroid by (1 + dS/dx) times the
    stage's error, or a stage worse than stated). `stage_measured_px` is the stage
    accuracy the data imply; `stage_consistent` whether the scatter's variance agrees with
    stage + noise within 4 sigma of its own spread (sqrt(2 / dof) relative).

    Parameters
    ----------
    curve : PhaseScurve
        The phase S-curve (its visit scatter, px, and dof).
    stage_px : float or None
        Stated stage accuracy on the detector (px, 1 sigma); None: not stated.
    noise_px : array [2]
        The mean's noise per axis (px).

    Returns
    -------
    dict
        ``visit_scatter_px``, ``noise_part_px``, ``stage_measured_px`` ([2] px each),
        ``visit_scatter_dof``, ``stage_stated_px``; with a stated stage also
        ``stage_fraction`` [2], ``unexplained_px`` [2] (px) and ``stage_consistent`` (bool), else
        None.
    """
    scatter = curve.visit_scatter_px
    noise = np.asarray(noise_px, dtype=float)
    out: dict = {
        "visit_scatter_px": scatter.tolist(),
        "visit_scatter_dof": curve.visit_scatter_dof,
        "noise_part_px": noise.tolist(),
        "stage_stated_px": stage_px,
        "stage_measured_px": np.sqrt(np.maximum(scatter**2 - noise**2, 0.0)).tolist(),
        "stage_fraction": None,
        "unexplained_px": None,
        "stage_consistent": None,
    }
    if stage_px is not None:
        explained = stage_px**2 + noise**2
        bound = 4 * np.sqrt(2 / max(curve.visit_scatter_dof, 1))
        out["stage_fraction"] = (stage_px**2 / np.maximum(scatter**2, 1e-30)).tolist()
        out["unexplained_px"] = np.sqrt(np.maximum(scatter**2 - explained, 0.0)).tolist()
        out["stage_consistent"] = bool(np.all(np.abs(scatter**2 / explained - 1) < bound))
    return out


def random_error_coverage(frames_px: np.ndarray, sigmas_px: np.ndarray) -> dict[str, float]:
    """How often the stated single-frame sigmas cover the frame-to-frame scatter.

    A frame's deviation from its position's mean, scaled by ``sqrt(f / (f - 1))``, has the
    single-frame error's distribution when the star does not move between the frames of a position
    (true on a bench whose stage is still during the frames).

    Parameters
    ----------
    frames_px : array [n, f, 2]
        Single-frame centroids at n positions (px).
    sigmas_px : array [n, f, 2]
        Their stated standard errors (px); non-finite or <= 0 ones are left out.

    Returns
    -------
    dict
        Per axis (``_x``, ``_y``): ``within_1_sigma``, ``within_2_sigma`` (fractions, nominal
        68.27 % and 95.45 %), ``z_rms`` (RMS of deviation / sigma) and ``frames`` (count); empty
        for f < 2, an axis left out when it has no usable frame.
    """
    frames_px = np.asarray(frames_px, dtype=float)
    sigmas_px = np.asarray(sigmas_px, dtype=float)
    n_frames = frames_px.shape[1]
    out: dict[str, float] = {}
    if n_frames < 2:
        return out
    deviation = (frames_px - frames_px.mean(axis=1, keepdims=True)) * np.sqrt(
        n_frames / (n_frames - 1)
    )
    for k, axis in enumerate("xy"):
        d, s = deviation[..., k].ravel(), sigmas_px[..., k].ravel()
        keep = np.isfinite(d) & np.isfinite(s) & (s > 0)
        if not keep.any():
            continue
        z = np.abs(d[keep] / s[keep])
        out[f"within_1_sigma_{axis}"] = float(np.mean(z <= 1.0))
        out[f"within_2_sigma_{axis}"] = float(np.mean(z <= 2.0))
        out[f"z_rms_{axis}"] = float(np.sqrt(np.mean(z**2)))
        out[f"frames_{axis}"] = int(keep.sum())
    return out
