"""Attitude-free focal length and principal point from inter-star angles (He et al. eq. 3-7, 12).

The measured unit vectors follow eq. 1, ``w = [-(x - cx), -(y - cy), f] / norm``, with the image
points and the principal point in mm (pixels times the pitch). The reference vectors are unit
vectors in any one frame (star catalogue, stage directions): only their dot products
``v_i . v_j`` enter, so neither the attitude nor the mounting misalignment matters.

- `lms_focal`: Gauss-Newton on ``R_ij = v_i.v_j - w_i.w_j`` over star pairs i < j (eq. 4-6), or
  on the focal length alone with the principal point held (eq. 12). Paper setting: 70 steps;
  this stops earlier once a step changes f by less than `tol_mm`.
- `ekf_focal`: the eq. 7 filter over batches of pairs, with the covariance update corrected to
  ``P_{k+1} = (I - K_k H_k) P_k``; the gain is computed in information form (the same matrix as
  ``P H^T (H P H^T + R)^-1``, cheaper for large batches). Paper setting: 200 steps.

Both covariances propagate the centroid noise through the pairs (pairs sharing a star are
correlated, as they are), with the pixel sigma estimated from the pair residuals unless given.
The EKF's own P treats the pair residuals as independent, so it is optimistic by a large factor
(about 7 for 60 stars, `tests/analysis/test_focal_estimators.py`): it sets the filter's gain
only, and the EKF reports the propagated covariance at its final state instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.analysis import geometry
from station.analysis.camera_models import SensorGeometry
from station.analysis.linear_solve import normal_inverse, solve_least_squares
from station.errors import AnalysisError

_LMS_ACQUIRE = (
    "the star pairs do not determine the principal point and focal length: spread the points "
    "over the field (or hold the principal point)"
)


@dataclass(frozen=True)
class FocalEstimate:
    """Result of LMS or EKF. Covariance over (cx_px, cy_px, f_mm) or, principal point held, (f_mm).

    `history` [steps + 1, 3] holds (cx_px, cy_px, f_mm) after each step (row 0: the start).
    """

    method: str
    focal_mm: float
    principal_point_px: np.ndarray
    covariance: np.ndarray
    history: np.ndarray
    n_pairs: int
    n_steps: int
    converged: bool
    pixel_sigma_px: float

    @property
    def focal_sigma_mm(self) -> float:
        return float(np.sqrt(self.covariance[-1, -1]))

    @property
    def principal_point_sigma_px(self) -> np.ndarray:
        if self.covariance.shape[0] == 1:
            return np.zeros(2)
        return np.sqrt(np.diag(self.covariance)[:2])


def _check(points_px: np.ndarray, refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.atleast_2d(np.asarray(points_px, dtype=float))
    v = np.atleast_2d(np.asarray(refs, dtype=float))
    if p.ndim != 2 or p.shape[1] != 2 or v.shape != (len(p), 3):
        raise AnalysisError(
            f"need image points [n, 2] and reference vectors [n, 3]; got {p.shape} and {v.shape}."
        )
    if len(p) < 3:
        raise AnalysisError(f"need at least 3 stars (3 pairs) for eq. 5; got {len(p)}.")
    return p, v / np.linalg.norm(v, axis=1, keepdims=True)


def star_pairs(n: int, max_pairs: int | None = None, seed: int = 0) -> np.ndarray:
    """Index pairs [m, 2] with i < j; a random subset of `max_pairs` if given (keyed by `seed`).

    Parameters
    ----------
    n : int
        Number of stars.
    max_pairs : int or None
        Keep at most this many pairs (a random subset, in index order); None: all.
    seed : int
        Seed of the subset draw.

    Returns
    -------
    array [m, 2]
        Integer index pairs (i, j), ``m = min(n (n - 1) / 2, max_pairs)``.
    """
    i, j = np.triu_indices(n, k=1)
    pairs = np.column_stack([i, j])
    if max_pairs is not None and len(pairs) > max_pairs:
        keep = np.random.default_rng(seed).choice(len(pairs), size=max_pairs, replace=False)
        pairs = pairs[np.sort(keep)]
    return pairs


def _model(points_mm: np.ndarray, state: np.ndarray, pairs: np.ndarray, with_points=False):
    """g_ij = w_i.w_j and its Jacobian [m, 3] with respect to (cx_mm, cy_mm, f_mm); with
    `with_points` also d g_ij / d (x_i, y_i) and d g_ij / d (x_j, y_j) in mm, [m, 2] each."""
    cx, cy, f = state
    u = np.column_stack(
        [-(points_mm[:, 0] - cx), -(points_mm[:, 1] - cy), np.full(len(points_mm), f)]
    )
    norm = np.linalg.norm(u, axis=1)
    w = u / norm[:, None]
    # d w / d (cx, cy, f): d u / d state = [[1,0,0],[0,1,0],[0,0,1]] (columns), then normalise.
    dw = np.empty((len(points_mm), 3, 3))
    for k in range(3):
        du = np.zeros(3)
        du[k] = 1.0
        dw[:, :, k] = (du[None, :] - w * (w @ du)[:, None]) / norm[:, None]
    wi, wj = w[pairs[:, 0]], w[pairs[:, 1]]
    g = np.sum(wi * wj, axis=1)
    dgi = np.einsum("mc,mck->mk", wj, dw[pairs[:, 0]])
    dgj = np.einsum("mc,mck->mk", wi, dw[pairs[:, 1]])
    if with_points:  # w depends on (x - cx, y - cy): d/dx_i = -d/dcx
        return g, dgi + dgj, -dgi[:, :2], -dgj[:, :2]
    return g, dgi + dgj


def _lms_covariance(resid, a, dgi, dgj, pairs, n_points, pixel_sigma_px, pitch_mm):
    """Sandwich covariance of the LMS step for centroid noise: ``s2 G G^T``,
    ``G = (A^T A)^-1 A^T J_pix`` with J_pix the pair sensitivities to the points (mm).
    Returns (covariance, pixel sigma px: the given one or the one estimated from `resid`)."""
    at_j = np.zeros((a.shape[1], n_points, 2))
    np.add.at(at_j, (slice(None), pairs[:, 0]), np.einsum("mk,mc->kmc", a, dgi))
    np.add.at(at_j, (slice(None), pairs[:, 1]), np.einsum("mk,mc->kmc", a, dgj))
    at_j = at_j.reshape(a.shape[1], -1)
    ata_inv = normal_inverse(a, "the LMS focal estimate's covariance", _LMS_ACQUIRE)
    gmat = ata_inv @ at_j
    if pixel_sigma_px is None:
        # E[RSS] = s2 * tr((I - H) J J^T), H the hat matrix of A
        trace = float(np.sum(dgi**2) + np.sum(dgj**2)) - float(np.sum(at_j * (ata_inv @ at_j)))
        s2_mm = float(resid @ resid) / max(trace, 1e-300)
    else:
        s2_mm = (pixel_sigma_px * pitch_mm) ** 2
    return s2_mm * gmat @ gmat.T, float(np.sqrt(s2_mm) / pitch_mm)


def _state_to_output(state_mm: np.ndarray, pitch_mm: float) -> np.ndarray:
    return np.array([state_mm[0] / pitch_mm, state_mm[1] / pitch_mm, state_mm[2]])


@dataclass(frozen=True)
class _PairProblem:
    """What both estimators work on: points [n, 2] mm, the star pairs [m, 2] and their reference
    dot products [m], the start state (cx_mm, cy_mm, f_mm) and the pitch (mm)."""

    points_mm: np.ndarray
    pairs: np.ndarray
    target: np.ndarray
    start_mm: np.ndarray
    pitch_mm: float

    def propagated(self, state, free, pixel_sigma_px):
        """`_lms_covariance` at `state` over the `free` parameters (mm units)."""
        g, jac, dgi, dgj = _model(self.points_mm, state, self.pairs, with_points=True)
        return _lms_covariance(
            self.target - g,
            jac[:, free],
            dgi,
            dgj,
            self.pairs,
            len(self.points_mm),
            pixel_sigma_px,
            self.pitch_mm,
        )

    def estimate(self, method, state, cov, free, history, n_steps, converged, sigma_px):
        """The `FocalEstimate` of a final `state` (mm) and its covariance (mm units)."""
        out_scale = np.array([1 / self.pitch_mm, 1 / self.pitch_mm, 1.0])[free]
        return FocalEstimate(
            method=method,
            focal_mm=float(state[2]),
            principal_point_px=state[:2] / self.pitch_mm,
            covariance=cov * np.outer(out_scale, out_scale),
            history=history,
            n_pairs=len(self.pairs),
            n_steps=n_steps,
            converged=converged,
            pixel_sigma_px=sigma_px,
        )


def _pair_problem(
    points_px, reference_vectors, sensor, principal_point_guess_px, max_pairs, seed, shuffle
) -> _PairProblem:
    """Checked inputs in mm, the pairs (shuffled, keyed by `seed`, with `shuffle`) and the start:
    the principal point guess (px; None: the array centre) and the sensor's focal length."""
    p, v = _check(points_px, reference_vectors)
    pitch_mm = sensor.pitch_mm
    pairs = star_pairs(len(p), max_pairs, seed)
    if shuffle:
        pairs = pairs[np.random.default_rng(seed).permutation(len(pairs))]
    target = np.sum(v[pairs[:, 0]] * v[pairs[:, 1]], axis=1)
    if principal_point_guess_px is None:
        principal_point_guess_px = geometry.array_centre_px(sensor.width_px, sensor.height_px)
    pp_mm = np.asarray(principal_point_guess_px, float) * pitch_mm
    start = np.array([*pp_mm, sensor.focal_length_mm])
    return _PairProblem(p * pitch_mm, pairs, target, start, pitch_mm)


def lms_focal(
    points_px: np.ndarray,
    reference_vectors: np.ndarray,
    sensor: SensorGeometry,
    principal_point_guess_px: tuple[float, float] | None = None,
    fix_principal_point: bool = False,
    max_steps: int = 70,
    tol_mm: float = 1e-10,
    max_pairs: int | None = None,
    seed: int = 0,
    pixel_sigma_px: float | None = None,
) -> FocalEstimate:
    """LMS estimate of (cx, cy, f) (eq. 6) or of f alone with the principal point held (eq. 12).

    The covariance propagates independent centroid noise of `pixel_sigma_px` per coordinate
    through the pairs (so pairs sharing a star are correlated, as they are); without it the
    pixel sigma is estimated from the pair residuals. Distortion left in the points is not in it.

    Parameters
    ----------
    points_px : array [n, 2]
        Image points (x, y) in px (pixel centres at integers), raw or distortion-corrected.
    reference_vectors : array [n, 3]
        Unit directions of the same stars (any one frame: only angles between them count).
    sensor : SensorGeometry
        Pixel pitch (um), array size (px; its centre is the default principal point guess) and
        the nominal focal length (mm) the estimate starts from.
    principal_point_guess_px : (float, float) or None
        Start of the principal point (px; held with `fix_principal_point`: eq. 12); None: the
        array centre ``((W - 1) / 2, (H - 1) / 2)``.
    fix_principal_point : bool
        Estimate f alone (eq. 12), the principal point held at its guess.
    max_steps, tol_mm : int, float
        Most Gauss-Newton steps; stop when every step is below `tol_mm` (mm).
    max_pairs, seed : int or None, int
        Use a random subset of the n(n-1)/2 pairs (keyed by `seed`) to bound the cost.
    pixel_sigma_px : float or None
        Centroid noise per coordinate (px); None: estimated from the pair residuals.

    Returns
    -------
    FocalEstimate
        Focal length (mm), principal point (px), their covariance and standard errors.
    """
    prob = _pair_problem(
        points_px, reference_vectors, sensor, principal_point_guess_px, max_pairs, seed, False
    )
    state = prob.start_mm.copy()
    free = [2] if fix_principal_point else [0, 1, 2]
    history = [_state_to_output(state, prob.pitch_mm)]
    converged = False
    for _ in range(max_steps):
        g, jac = _model(prob.points_mm, state, prob.pairs)
        step = solve_least_squares(
            jac[:, free], prob.target - g, "the LMS focal step", _LMS_ACQUIRE
        ).coef
        state[free] += step
        history.append(_state_to_output(state, prob.pitch_mm))
        if not np.all(np.isfinite(state)):
            raise AnalysisError(
                "LMS diverged; check the sensor's focal_length_mm, the principal point guess and "
                "the pitch."
            )
        if np.all(np.abs(step) < tol_mm):
            converged = True
            break
    cov, sigma_px = prob.propagated(state, free, pixel_sigma_px)
    method = "lms-f" if fix_principal_point else "lms"
    return prob.estimate(
        method, state, cov, free, np.array(history), len(history) - 1, converged, sigma_px
    )


def _filter(pts, target, pairs, state, cov, free, n_steps, cos_sigma):
    """Eq. 7 over `n_steps` batches of `pairs` (state, P updated in place); history rows."""
    batches = np.array_split(np.arange(len(pairs)), min(n_steps, len(pairs)))
    history = []
    r_inv = 1.0 / cos_sigma**2
    for k in range(n_steps):
        idx = batches[k % len(batches)]
        g, jac = _model(pts, state, pairs[idx])
        h = jac[:, free]
        cov_post = np.linalg.inv(np.linalg.inv(cov) + r_inv * h.T @ h)
        gain = cov_post @ h.T * r_inv  # == P H^T (H P H^T + R)^-1
        state[free] += gain @ (target[idx] - g)
        cov = (np.eye(len(free)) - gain @ h) @ cov
        history.append(state.copy())
    return history


def ekf_focal(
    points_px: np.ndarray,
    reference_vectors: np.ndarray,
    sensor: SensorGeometry,
    principal_point_guess_px: tuple[float, float] | None = None,
    fix_principal_point: bool = False,
    n_steps: int = 200,
    cos_sigma: float | None = None,
    pixel_sigma_px: float | None = None,
    initial_sigma: tuple[float, float] = (100.0, 1.0),
    max_pairs: int | None = None,
    seed: int = 0,
) -> FocalEstimate:
    """EKF estimate of (cx, cy, f) (eq. 7, corrected covariance update) over `n_steps` batches.

    The state is static (no process noise). Star pairs are shuffled (keyed by `seed`) and split into
    `n_steps` batches; each step linearises ``g_ij`` at the current state (H_k) and updates with the
    residuals ``v_i.v_j - g_ij``. `cos_sigma` is the standard deviation of one dot product; by
    default ``sqrt(2) * pixel_sigma_px * pitch / f * sin(median pair angle)`` (f: the sensor's
    nominal focal length). Without `pixel_sigma_px` the filter runs twice: first with the RMS of
    the residuals at the start as `cos_sigma`, then with the pixel sigma estimated from that
    pass's residuals (as in LMS).

    Parameters
    ----------
    points_px, reference_vectors, sensor, principal_point_guess_px
        As `lms_focal` takes them ([n, 2] px, [n, 3] unit vectors, SensorGeometry, px or None),
        and so are fix_principal_point, max_pairs, seed, pixel_sigma_px (without it: two
        passes, above).
    n_steps, cos_sigma, initial_sigma : int, float or None, (float, float)
        Filter updates; sigma of one dot product (default above); sigmas of P_0 (px, mm).

    Returns
    -------
    FocalEstimate
        As `lms_focal`; its covariance propagates the pixel sigma at the final state.
    """
    prob = _pair_problem(
        points_px, reference_vectors, sensor, principal_point_guess_px, max_pairs, seed, True
    )
    pts, target, pairs, pitch_mm = prob.points_mm, prob.target, prob.pairs, prob.pitch_mm
    free = np.array([2] if fix_principal_point else [0, 1, 2])
    sig0 = np.array([initial_sigma[0] * pitch_mm, initial_sigma[0] * pitch_mm, initial_sigma[1]])
    cov0 = np.diag(sig0[free] ** 2)
    if cos_sigma is None:
        sigma_px = pixel_sigma_px
        if sigma_px is None:
            first = prob.start_mm.copy()
            g0, _ = _model(pts, first, pairs)
            _filter(
                pts, target, pairs, first, cov0, free, n_steps, np.sqrt(np.mean((target - g0) ** 2))
            )
            _, sigma_px = prob.propagated(first, free, None)
        angle = np.median(np.arccos(np.clip(target, -1.0, 1.0)))
        cos_sigma = np.sqrt(2.0) * sigma_px * pitch_mm / sensor.focal_length_mm * np.sin(angle)
    state = prob.start_mm.copy()
    steps = _filter(pts, target, pairs, state, cov0, free, n_steps, cos_sigma)
    history = np.array([_state_to_output(h, pitch_mm) for h in [prob.start_mm, *steps]])
    cov, sigma_px = prob.propagated(state, free, pixel_sigma_px)
    converged = bool(abs(history[-1][2] - history[-2][2]) < 1e-6)
    method = "ekf-f" if fix_principal_point else "ekf"
    return prob.estimate(method, state, cov, free, history, n_steps, converged, sigma_px)
