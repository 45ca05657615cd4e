"""Checked linear least squares: a solve that proves the data determine every unknown.

The rule (docs/results.md, "Determined solves"): the design's columns are scaled to unit norm,
and every singular value of the scaled design must exceed `RELATIVE_SINGULAR_MIN` (1e-10) of the
largest. Then the solution is the SVD solve of the scaled design (the same numbers as
`np.linalg.lstsq` within rounding). Otherwise the unknowns are not determined: the solve raises
`AnalysisError` naming the quantity, the unknowns the weakest direction lives in and what to
acquire. A caller that can drop a term the data cannot resolve does so *before* the solve, by a
rule it records in its results (e.g. the S-curve fit's ``dropped_terms``); nothing here drops
silently, and no tiny singular value ever reaches a result (it would on another CPU give another
number).

`require_small` is the sanity guard on a result that must be small (an error, an offset
error, a residual; px): a non-finite value or one above the limit is an `AnalysisError`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from station.errors import AnalysisError

RELATIVE_SINGULAR_MIN = 1e-10  # smallest singular value / largest, of the column-scaled design
ERROR_LIMIT_PX = 1.0  # an error, offset error or residual above this is not a result


@dataclass(frozen=True)
class LinearFit:
    """A determined least-squares solution of ``design @ coef = target``.

    coef: ``[p]`` or ``[p, k]`` (one column per target column), in the design's units.
    normal_inverse: ``[p, p]`` ``(A^T A)^-1``; times the residual variance it is the covariance.
    singular_values: of the column-scaled design, descending, relative to the largest.
    residual_ss: sum of squared residuals (scalar, or ``[k]``); dof: equations minus unknowns.
    """

    coef: np.ndarray
    normal_inverse: np.ndarray
    singular_values: np.ndarray
    residual_ss: np.ndarray | float
    dof: int


def solve_least_squares(
    design: np.ndarray,
    target: np.ndarray,
    quantity: str,
    acquire: str,
    names: Sequence[str] | None = None,
) -> LinearFit:
    """Least-squares ``design [n, p] @ coef = target [n] or [n, k]``, checked determined.

    Solved by SVD of the column-scaled design.

    Parameters
    ----------
    design : array [n, p]
        The design matrix, n >= p.
    target : array [n] or [n, k]
        The data (one column per right-hand side).
    quantity, acquire : str
        What is being fitted, named in any error; what data would determine it (the advice).
    names : sequence of str or None
        The ``p`` unknowns' names, for the error message (default ``c0..``).

    Returns
    -------
    LinearFit
        ``coef`` [p] or [p, k] in the design's units, ``normal_inverse`` [p, p], the relative
        singular values, the residual sum of squares and the degrees of freedom.

    Raises
    ------
    AnalysisError
        Fewer equations than unknowns, a non-finite value, a zero column, or a scaled singular
        value at or below `RELATIVE_SINGULAR_MIN` (naming the unknowns involved).
    """
    a = np.asarray(design, dtype=float)
    b = np.asarray(target, dtype=float)
    n, p = a.shape
    names = list(names) if names is not None else [f"c{j}" for j in range(p)]
    if n < p:
        raise AnalysisError(f"{quantity}: {n} equations for {p} unknowns; {acquire}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise AnalysisError(
            f"{quantity}: the design or the data hold non-finite values; check the input "
            f"measurements, then {acquire}"
        )
    norms = np.sqrt(np.sum(a**2, axis=0))
    if np.any(norms == 0):
        zero = [names[j] for j in np.flatnonzero(norms == 0)]
        raise AnalysisError(
            f"{quantity}: the data do not constrain {', '.join(zero)} at all; {acquire}"
        )
    u, s, vt = np.linalg.svd(a / norms, full_matrices=False)
    relative = s / s[0]
    if relative[-1] <= RELATIVE_SINGULAR_MIN:
        weak = vt[-1] ** 2
        involved = [names[j] for j in np.argsort(weak)[::-1] if weak[j] > 0.05]
        raise AnalysisError(
            f"{quantity} is not determined by the data: a singular value of the scaled design "
            f"is {relative[-1]:.1e} of the largest (needs > {RELATIVE_SINGULAR_MIN:.0e}), the "
            f"undetermined combination involves {', '.join(involved)}; {acquire}"
        )
    ub = u.T @ b
    scaled = vt.T @ (ub / (s if b.ndim == 1 else s[:, None]))
    coef = scaled / (norms if b.ndim == 1 else norms[:, None])
    resid = b - a @ coef
    normal_inverse = (vt.T / s**2) @ vt / np.outer(norms, norms)
    return LinearFit(
        coef=coef,
        normal_inverse=normal_inverse,
        singular_values=relative,
        residual_ss=np.sum(resid**2, axis=0),
        dof=n - p,
    )


def normal_inverse(design: np.ndarray, quantity: str, acquire: str) -> np.ndarray:
    """``(A^T A)^-1`` ``[p, p]`` of ``design [n, p]``, checked determined like
    `solve_least_squares` (the covariance of its solution, per unit target variance).

    Parameters
    ----------
    design : array [n, p]
        The design matrix.
    quantity, acquire : str
        What is being fitted, named in any error; what data would determine it (the advice).

    Returns
    -------
    array [p, p]
        ``(A^T A)^-1`` in the inverse squared units of the design's columns.
    """
    a = np.asarray(design, dtype=float)
    return solve_least_squares(a, np.zeros(len(a)), quantity, acquire).normal_inverse


def require_invertible(matrix: np.ndarray, quantity: str, acquire: str) -> None:
    """`AnalysisError` unless the square ``matrix`` (rows and columns scaled to unit norm) has
    every singular value above `RELATIVE_SINGULAR_MIN` of the largest, and is finite.

    Parameters
    ----------
    matrix : array [p, p]
        A square matrix (e.g. a Fisher or normal matrix).
    quantity, acquire : str
        What is being fitted, named in any error; what data would determine it (the advice).

    Raises
    ------
    AnalysisError
        A non-finite value, a zero row or column, or a too small scaled singular value.
    """
    m = np.asarray(matrix, dtype=float)
    if not np.all(np.isfinite(m)):
        raise AnalysisError(f"{quantity}: non-finite values; {acquire}")
    row = np.sqrt(np.sum(m**2, axis=1))
    col = np.sqrt(np.sum(m**2, axis=0))
    if np.any(row == 0) or np.any(col == 0):
        raise AnalysisError(f"{quantity} is singular (a zero row or column); {acquire}")
    s = np.linalg.svd(m / row[:, None] / col, compute_uv=False)
    if s[-1] <= RELATIVE_SINGULAR_MIN * s[0]:
        raise AnalysisError(
            f"{quantity} is singular: a singular value is {s[-1] / s[0]:.1e} of the largest "
            f"(needs > {RELATIVE_SINGULAR_MIN:.0e}); {acquire}"
        )


def require_small(
    quantity: str, values_px, limit_px: float = ERROR_LIMIT_PX, what: str = ""
) -> None:
    """The sanity guard on a result that must be small (px): `AnalysisError` naming `quantity`
    when a value is not finite or its magnitude exceeds `limit_px`. ``what`` adds the advice.

    Parameters
    ----------
    quantity : str
        What the values are, named in the error.
    values_px : array, any shape
        The values (px).
    limit_px : float
        Largest magnitude allowed (px).
    what : str
        The advice in the error; empty: a default one.

    Raises
    ------
    AnalysisError
        A value is not finite or exceeds `limit_px` in magnitude.
    """
    v = np.asarray(values_px, dtype=float)
    advice = what or "the fit is not determined by these data; scan more positions"
    if not np.all(np.isfinite(v)):
        raise AnalysisError(f"{quantity} is not finite; {advice}")
    if v.size and np.max(np.abs(v)) > limit_px:
        raise AnalysisError(
            f"{quantity} reaches {np.max(np.abs(v)):.4g} px, above the {limit_px:g} px any "
            f"such figure can be; {advice}"
        )
