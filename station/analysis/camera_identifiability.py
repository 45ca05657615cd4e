"""Identifiability of a camera-model fit: the parameter correlations, the condition number of
the column-equilibrated normal matrix and its near-null direction
(`camera_models.CameraModelFit.identifiability`)."""

from __future__ import annotations

from typing import Any

import numpy as np

DEGENERATE_CORRELATION = 0.99  # |rho| above this between two parameters: flagged as degenerate
NEAR_NULL_CONDITION = 1e8  # condition number of the equilibrated normal matrix flagged near-null
NULL_COMPONENT = 0.1  # components of the near-null direction listed (equilibrated units)


def identifiability(cov: np.ndarray, names: list[str], jac: np.ndarray) -> dict[str, Any]:
    """What the data determine of a fit.

    Parameters
    ----------
    cov : array [p, p]
        Parameter covariance, in the units of `names`.
    names : list of str
        The p parameter names (``cx_px``, ``cy_px`` and ``m_u_deg``... are looked up).
    jac : array [rows, p]
        Jacobian of the weighted residuals at the solution.

    Returns
    -------
    dict
        `correlation` ([p, p] list), `degenerate_pairs` (|rho| > `DEGENERATE_CORRELATION`),
        `pp_misalignment_max_abs_correlation` (None without both), `condition_number` of the
        column-equilibrated normal matrix ``J^T J``, `near_null` (above `NEAR_NULL_CONDITION`)
        and `near_null_direction` (unit eigenvector of the smallest eigenvalue, components above
        `NULL_COMPONENT` by name, in equilibrated units: each column of J scaled to norm 1).
    """
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    safe = np.where(sig > 0, sig, 1.0)
    rho = np.clip(cov / np.outer(safe, safe), -1.0, 1.0)
    pairs = [
        {"parameters": [names[i], names[j]], "correlation": float(rho[i, j])}
        for i in range(len(names))
        for j in range(i + 1, len(names))
        if abs(rho[i, j]) > DEGENERATE_CORRELATION
    ]
    pp = [names.index(k) for k in ("cx_px", "cy_px") if k in names]
    mis = [names.index(k) for k in ("m_u_deg", "m_v_deg", "m_w_deg") if k in names]
    pp_mis = float(np.max(np.abs(rho[np.ix_(pp, mis)]))) if pp and mis else None
    norms = np.linalg.norm(jac, axis=0)
    norms[norms == 0] = 1.0
    values, vectors = np.linalg.eigh((jac / norms).T @ (jac / norms))
    condition = float(values[-1] / values[0]) if values[0] > 0 else float("inf")
    null = vectors[:, 0] * np.sign(vectors[np.argmax(np.abs(vectors[:, 0])), 0])
    return {
        "correlation": rho.tolist(),
        "degenerate_pairs": pairs,
        "pp_misalignment_max_abs_correlation": pp_mis,
        "condition_number": condition,
        "near_null": condition > NEAR_NULL_CONDITION,
        "near_null_direction": {
            names[k]: float(null[k]) for k in np.flatnonzero(np.abs(null) > NULL_COMPONENT)
        },
    }
