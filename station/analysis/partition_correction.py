"""The partition model's regional correction (He et al. section 3.2.4): a piecewise affine
displacement in mm on a grid of regions of the ideal image plane, fitted to what a global
(brown) model leaves, neighbouring regions with the same field merged. Wrapped in
`residual_correction.OrthogonalCorrection` by the camera fit, so it cannot take the global
model's parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.analysis.linear_solve import solve_least_squares
from station.errors import AnalysisError


@dataclass
class PartitionCorrection:
    """Piecewise affine correction in mm (section 3.2.4) on a grid of regions of the ideal plane.

    Cell ``(i, j)`` of the ``grid x grid`` split of `bounds_mm` belongs to group
    ``group_of_cell[j, i]`` (-1: no correction, too few points). Group ``g`` adds
    ``coef[g] @ (1, (x - x0) / scale, (y - y0) / scale)`` mm with ``(x0, y0) = origin_mm[g]``.
    `covariance[g]` (6 x 6, order ``coef[g].ravel()``) is conditional on the global model.
    """

    bounds_mm: tuple[np.ndarray, np.ndarray]
    grid: int
    group_of_cell: np.ndarray
    origin_mm: np.ndarray
    coef: np.ndarray
    covariance: np.ndarray
    scale_mm: float

    @property
    def n_groups(self) -> int:
        return len(self.coef)

    @property
    def n_params(self) -> int:
        return 6 * self.n_groups

    def cells(self, xy_mm: np.ndarray) -> np.ndarray:
        """Flat cell index (row-major, y then x) of points [n, 2] mm, clipped to the grid.

        Parameters
        ----------
        xy_mm : array [n, 2]
            Ideal points (mm); outside `bounds_mm` they fall in the nearest edge cell.

        Returns
        -------
        array [n] of int
            ``j * grid + i`` for cell column i (x) and row j (y).
        """
        lo, hi = self.bounds_mm
        ij = np.floor((xy_mm - lo) / (hi - lo) * self.grid).astype(int)
        ij = np.clip(ij, 0, self.grid - 1)
        return ij[:, 1] * self.grid + ij[:, 0]

    def groups(self, xy_mm: np.ndarray) -> np.ndarray:
        """Group of each point's cell (-1: uncorrected).

        Parameters
        ----------
        xy_mm : array [n, 2]
            Ideal image points, mm.

        Returns
        -------
        array [n] of int
            Index into `coef` and `origin_mm`, or -1.
        """
        return self.group_of_cell.ravel()[self.cells(xy_mm)]

    def delta_mm(self, xy_mm: np.ndarray) -> np.ndarray:
        """The regional affine correction (mm) at ideal points; 0 in uncorrected cells.

        Parameters
        ----------
        xy_mm : array [n, 2]
            Ideal points (mm) about the principal point.

        Returns
        -------
        array [n, 2]
            The correction in mm.
        """
        g = self.groups(xy_mm)
        out = np.zeros_like(xy_mm)
        ok = g >= 0
        if np.any(ok):
            loc = (xy_mm[ok] - self.origin_mm[g[ok]]) / self.scale_mm
            feats = np.column_stack([np.ones(ok.sum()), loc])
            out[ok] = np.einsum("nck,nk->nc", self.coef[g[ok]], feats)
        return out

    def jac_xy(self, xy_mm: np.ndarray) -> np.ndarray:
        """d correction / d ideal point: each group's affine slope (0 where uncorrected).

        Parameters
        ----------
        xy_mm : array [n, 2]
            Points in mm.

        Returns
        -------
        array [n, 2, 2]
            ``[point, component, coordinate]`` (mm per mm).
        """
        g = self.groups(xy_mm)
        out = np.zeros((len(xy_mm), 2, 2))
        ok = g >= 0
        out[ok] = self.coef[g[ok]][:, :, 1:] / self.scale_mm
        return out

    def to_dict(self) -> dict:
        """What the run file records of the regions.

        Returns
        -------
        dict
            ``grid``, ``bounds_mm``, ``group_of_cell`` [grid, grid], ``origin_mm`` [g, 2] and
            ``coef_mm`` [g, 2, 3] (mm), ``scale_mm``.
        """
        return {
            "grid": self.grid,
            "bounds_mm": [np.asarray(b).tolist() for b in self.bounds_mm],
            "group_of_cell": self.group_of_cell.tolist(),
            "origin_mm": self.origin_mm.tolist(),
            "coef_mm": self.coef.tolist(),
            "scale_mm": self.scale_mm,
        }


def _affine_fit(xy_mm, target_mm, origin, scale, sigma_mm):
    """Least-squares affine field [2, 3] and its 6 x 6 covariance."""
    a = np.column_stack([np.ones(len(xy_mm)), (xy_mm - origin) / scale])
    fit = solve_least_squares(
        a,
        target_mm,
        "a region's affine correction",
        "the region's points are collinear: measure more points spread over it",
        ["offset", "x", "y"],
    )
    coef = fit.coef
    resid = target_mm - a @ coef
    dof = max(2 * len(xy_mm) - 6, 1)
    s2 = float(np.sum(resid**2) / dof) if sigma_mm is None else sigma_mm**2
    cov3 = fit.normal_inverse * s2
    return coef.T, np.kron(np.eye(2), cov3)


def _cell_fits(ideal_mm, target_mm, cell, layout, min_points):
    """``{cell: (origin_mm, coef [2, 3])}``: the affine field of each grid cell with at least
    `min_points` points that determine one; ``layout = (lo_mm, size_mm, scale_mm, grid)``."""
    lo, size, scale, grid = layout
    fits: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for c in range(grid * grid):
        sel = cell == c
        if sel.sum() >= min_points:
            origin = lo + (np.array([c % grid, c // grid]) + 0.5) * size
            try:
                coef = _affine_fit(ideal_mm[sel], target_mm[sel], origin, scale, None)[0]
            except AnalysisError:
                continue  # its points do not determine an affine field: uncorrected, like too few
            fits[c] = (origin, coef)
    return fits


def _merged_cells(fits, layout, merge_tol_mm):
    """``root(cell) -> cell``: the group of each fitted cell after merging 4-neighbours whose
    fields differ by less than `merge_tol_mm` at their corners (union-find in cell order)."""
    lo, size, scale, grid = layout
    parent = {c: c for c in fits}

    def root(c: int) -> int:
        while parent[c] != c:
            c = parent[c]
        return c

    def field_at(c: int, pts: np.ndarray) -> np.ndarray:
        origin, coef = fits[c]
        return np.column_stack([np.ones(len(pts)), (pts - origin) / scale]) @ coef.T

    for c in fits:
        for nb in (c + 1 if (c + 1) % grid else -1, c + grid):
            if nb not in fits:
                continue
            corners = []
            for k in (c, nb):
                x0 = lo + np.array([k % grid, k // grid]) * size
                corners += [x0, x0 + [size[0], 0], x0 + [0, size[1]], x0 + size]
            pts = np.array(corners)
            if np.max(np.linalg.norm(field_at(c, pts) - field_at(nb, pts), axis=1)) < merge_tol_mm:
                parent[root(nb)] = root(c)
    return root


def fit_partition_correction(
    ideal_mm: np.ndarray,
    target_mm: np.ndarray,
    bounds_mm: tuple[np.ndarray, np.ndarray],
    grid: int = 4,
    merge_tol_mm: float = 0.0,
    min_points: int = 12,
    sigma_mm: float | None = None,
) -> PartitionCorrection:
    """Fit per-cell affine corrections, merge 4-neighbour cells whose fields differ by less than
    `merge_tol_mm` at their corners, and refit each merged group as one region. A cell with
    fewer than `min_points` points, or whose points do not determine an affine field
    (collinear), stays uncorrected (group -1).

    Parameters
    ----------
    ideal_mm : array [n, 2]
        Ideal image points (mm, about the principal point).
    target_mm : array [n, 2]
        The correction wanted at each point (mm).
    bounds_mm : (array [2], array [2])
        Lower and upper corner (x, y) of the gridded area (mm).
    grid : int
        Cells per side.
    merge_tol_mm : float
        Largest corner difference (mm) of two neighbours' fields that are merged.
    min_points : int
        Fewest points of a corrected cell.
    sigma_mm : float or None
        Known point noise (mm); None scales the covariances by the residual variance.

    Returns
    -------
    PartitionCorrection
        The regions, their affine fields [g, 2, 3] and covariances [g, 6, 6].
    """
    if grid < 1:
        raise AnalysisError(f"partition grid must be >= 1, got {grid}.")
    lo, hi = (np.asarray(b, dtype=float) for b in bounds_mm)
    scale = float(np.max(hi - lo) / grid)
    shell = PartitionCorrection(
        (lo, hi),
        grid,
        np.zeros((grid, grid), int),
        np.zeros((0, 2)),
        np.zeros((0, 2, 3)),
        np.zeros((0, 6, 6)),
        scale,
    )
    cell = shell.cells(ideal_mm)
    size = (hi - lo) / grid
    fits = _cell_fits(ideal_mm, target_mm, cell, (lo, size, scale, grid), min_points)
    root = _merged_cells(fits, (lo, size, scale, grid), merge_tol_mm)
    roots = sorted({root(c) for c in fits})
    group_of_cell = -np.ones(grid * grid, dtype=int)
    origins, coefs, covs = [], [], []
    for g, r in enumerate(roots):
        members = [c for c in fits if root(c) == r]
        group_of_cell[members] = g
        sel = np.isin(cell, members)
        origin = ideal_mm[sel].mean(axis=0)
        coef, cov = _affine_fit(ideal_mm[sel], target_mm[sel], origin, scale, sigma_mm)
        origins.append(origin)
        coefs.append(coef)
        covs.append(cov)
    return PartitionCorrection(
        (lo, hi),
        grid,
        group_of_cell.reshape(grid, grid),
        np.array(origins).reshape(-1, 2),
        np.array(coefs).reshape(-1, 2, 3),
        np.array(covs).reshape(-1, 6, 6),
        scale,
    )
