"""Calibration metrics: inter-star angle deviation (He et al. eq. 13), angle-set deviation J
(eq. 14) and the attitude error of QUEST solutions on sets of vector pairs.

Vectors are unit vectors [n, 3]: `measured` from the calibrated camera model (eq. 1), `reference`
from the catalogue or the stage. Angles are computed as ``atan2(|a x b|, a . b)``, exact also for
close pairs where ``acos`` loses precision. Results are in radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.errors import AnalysisError


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.atleast_2d(np.asarray(v, dtype=float))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _pair_angles(vectors: np.ndarray) -> np.ndarray:
    """Matrix [n, n] of angles between all vectors (rad)."""
    v = _unit(vectors)
    cross = np.linalg.norm(np.cross(v[:, None, :], v[None, :, :]), axis=2)
    return np.arctan2(cross, v @ v.T)


def _checked(measured: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, v = _unit(measured), _unit(reference)
    if w.shape != v.shape or w.shape[1] != 3 or len(w) < 2:
        raise AnalysisError(
            f"need two matching sets of >= 2 unit vectors [n, 3]; got {w.shape} and {v.shape}."
        )
    return w, v


def angular_distance_deviation_rad(
    measured: np.ndarray, reference: np.ndarray, pairs: str = "ordered"
) -> float:
    """Statistical deviation of inter-star angular distance, eq. 13:
    ``dr = (1 / sqrt(N)) sqrt(2 / (N (N + 1)) sum [theta_w - theta_v]^2)``.

    Parameters
    ----------
    measured, reference : arrays [N, 3]
        Unit vectors of the same stars (each set in its own frame: only angles count).
    pairs : {"ordered", "upper"}
        Sum over all ordered pairs (i, j) as printed (the diagonal is zero), or over i < j
        only (a factor sqrt(2) smaller).

    Returns
    -------
    float
        The deviation (rad).
    """
    w, v = _checked(measured, reference)
    diff2 = (_pair_angles(w) - _pair_angles(v)) ** 2
    if pairs == "ordered":
        total = float(diff2.sum())
    elif pairs == "upper":
        total = float(np.triu(diff2, k=1).sum())
    else:
        raise AnalysisError(f"pairs must be 'ordered' or 'upper', got {pairs!r}.")
    n = len(w)
    return float(np.sqrt(2.0 / (n * (n + 1)) * total) / np.sqrt(n))


@dataclass(frozen=True)
class AngleSetDeviation:
    """Eq. 14 over pairs i < j: signed ``sum(sin Theta_ij - sin theta_ij)`` and absolute
    ``sum |sin Theta_ij - sin theta_ij|`` (Theta reference, theta measured), and the pair count."""

    signed: float
    absolute: float
    n_pairs: int


def angle_set_deviation(measured: np.ndarray, reference: np.ndarray) -> AngleSetDeviation:
    """Angle-set deviation J of eq. 14, signed and absolute, over the pairs i < j.

    Parameters
    ----------
    measured, reference : array [n, 3]
        Matching direction sets (normalised here), n >= 2; any frames (only angles count).

    Returns
    -------
    AngleSetDeviation
        Signed and absolute sums of ``sin Theta_ij - sin theta_ij`` (dimensionless) and the
        number of pairs ``n (n - 1) / 2``.

    Raises
    ------
    AnalysisError
        The sets do not match or hold fewer than 2 vectors.
    """
    w, v = _checked(measured, reference)
    iu = np.triu_indices(len(w), k=1)
    diff = np.sin(_pair_angles(v)[iu]) - np.sin(_pair_angles(w)[iu])
    return AngleSetDeviation(float(diff.sum()), float(np.abs(diff).sum()), len(diff))


def quest(
    body: np.ndarray, reference: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """QUEST attitude (Shuster).

    Newton iteration on the characteristic equation from ``lambda = sum(weights)``. Near a half
    turn the QUEST formula is singular (gamma ~ 0): when the QUEST quaternion does not reach the
    eigenvalue ``q^T K q = lambda`` of Davenport's K, the q-method eigenvector is used instead (the
    exact solution QUEST approximates).

    Parameters
    ----------
    body, reference : arrays [n, 3]
        Unit vectors of the same stars in the body and the reference frame.
    weights : array [n] or None
        Weights of the pairs (default 1 each).

    Returns
    -------
    q : array [4]
        Quaternion ``(x, y, z, w)``.
    A : array [3, 3]
        Attitude matrix with ``body ~ A @ reference``.
    """
    b, r = _checked(body, reference)
    a = np.full(len(b), 1.0 / len(b)) if weights is None else np.asarray(weights, dtype=float)
    mat_b = (a[:, None] * b).T @ r
    s = mat_b + mat_b.T
    z = np.sum(a[:, None] * np.cross(b, r), axis=0)
    sigma = np.trace(mat_b)
    kappa = 0.5 * (np.trace(s) ** 2 - np.trace(s @ s))  # trace of adj(S)
    delta = np.linalg.det(s)
    ca, cb = sigma**2 - kappa, sigma**2 + z @ z
    cc, cd = delta + z @ s @ z, z @ s @ s @ z
    lam = float(a.sum())
    for _ in range(50):
        poly = lam**4 - (ca + cb) * lam**2 - cc * lam + (ca * cb + cc * sigma - cd)
        dpoly = 4 * lam**3 - 2 * (ca + cb) * lam - cc
        step = poly / dpoly
        lam -= step
        if abs(step) < 1e-15:
            break
    alpha = lam**2 - sigma**2 + kappa
    beta = lam - sigma
    gamma = (lam + sigma) * alpha - delta
    x = (alpha * np.eye(3) + beta * s + s @ s) @ z
    k = np.zeros((4, 4))
    k[:3, :3] = s - sigma * np.eye(3)
    k[:3, 3] = k[3, :3] = z
    k[3, 3] = sigma
    norm = np.sqrt(gamma**2 + x @ x)
    q = np.append(x, gamma) / norm if norm > 0 else np.zeros(4)
    if not abs(q @ k @ q - lam) < 1e-9 * max(lam, 1e-300):
        q = np.linalg.eigh(k)[1][:, -1]  # QUEST singular (rotation near a half turn)
    return q, _quat_to_matrix(q)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Attitude matrix of quaternion (x, y, z, w), Shuster's convention (body = A @ ref)."""
    e, w = q[:3], q[3]
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    return (w**2 - e @ e) * np.eye(3) + 2 * np.outer(e, e) - 2 * w * ex


def rotation_angle_rad(rotation: np.ndarray) -> float:
    """Rotation angle (rad) of a 3 x 3 rotation matrix (atan2 form, precise near zero).

    Parameters
    ----------
    rotation : array [3, 3]
        A proper orthogonal matrix (det +1).

    Returns
    -------
    float
        The angle in [0, pi] (rad).
    """
    r = np.asarray(rotation, dtype=float)
    sin_half2 = 0.5 * np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return float(np.arctan2(sin_half2, (np.trace(r) - 1.0) / 2.0))


def quest_attitude_errors_rad(
    measured: np.ndarray,
    reference: np.ndarray,
    set_size: int = 10,
    true_attitude: np.ndarray | None = None,
) -> np.ndarray:
    """Attitude error (rad) of QUEST on consecutive sets of `set_size` vector pairs.

    Each set's QUEST matrix A (measured ~ A @ reference) is compared with `true_attitude`
    (identity by default: reference already in the sensor frame); the error is the rotation angle
    of ``A @ true_attitude.T``. Leftover pairs that do not fill a set are not used.

    Parameters
    ----------
    measured, reference : array [n, 3]
        Matching direction sets (normalised here): sensor frame and reference frame.
    set_size : int
        Vector pairs per QUEST solution (>= 2).
    true_attitude : array [3, 3] or None
        The attitude the sets are compared with (measured ~ A @ reference); None: identity.

    Returns
    -------
    array [n // set_size]
        The attitude error of each set (rad).

    Raises
    ------
    AnalysisError
        ``set_size < 2`` or fewer than `set_size` pairs.
    """
    w, v = _checked(measured, reference)
    if set_size < 2 or len(w) < set_size:
        raise AnalysisError(f"need sets of >= 2 pairs and at least one set; set_size={set_size}.")
    truth = np.eye(3) if true_attitude is None else np.asarray(true_attitude, dtype=float)
    errors = []
    for k in range(len(w) // set_size):
        sl = slice(k * set_size, (k + 1) * set_size)
        _, att = quest(w[sl], v[sl])
        errors.append(rotation_angle_rad(att @ truth.T))
    return np.array(errors)


def out_of_fold_vectors(
    directions: np.ndarray, pixels: np.ndarray, fit, folds: int = 5, seed: int = 0
) -> np.ndarray:
    """Unit vectors of the pixels, each from a model fitted without its fold. Metrics on these
    vectors are hold-out figures: the points they score did not shape the model.

    Parameters
    ----------
    directions : array [n, 3]
        Reference unit directions.
    pixels : array [n, 2]
        Measured points (px).
    fit : callable
        ``fit(directions_train, pixels_train)`` returns a function pixels -> unit vectors (in
        one frame common to all folds, e.g. the nominal stage frame).
    folds, seed : int
        Number of folds; a random split keyed by `seed` (that of
        `camera_selection.select_model`).

    Returns
    -------
    array [n, 3]
        The out-of-fold unit vectors.
    """
    d = np.atleast_2d(np.asarray(directions, dtype=float))
    p = np.atleast_2d(np.asarray(pixels, dtype=float))
    if len(d) != len(p) or not 2 <= folds <= len(d):
        raise AnalysisError(
            f"need matching directions and pixels and 2 <= folds <= n; got {len(d)}, {len(p)}, "
            f"{folds} folds."
        )
    fold_of = np.random.default_rng(seed).permutation(len(d)) % folds
    out = np.empty((len(d), 3))
    for k in range(folds):
        train, test = fold_of != k, fold_of == k
        out[test] = _unit(fit(d[train], p[train])(p[test]))
    return out
