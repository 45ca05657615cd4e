"""Model-free corrections on top of a parametric camera model, kept out of its parameter split.

A parametric model (brown, polynomial, Zernike) cannot hold a local feature of a real lens, e.g.
a bump of a measured distortion map narrower than the field (docs/results.md, sim-lens-map). Two
corrections are fitted to the residuals of the parametric fit, in ideal mm about the principal
point (``distorted = ideal + delta_parametric(ideal) + delta_correction(ideal)``):

- `SmoothResidualField`: a thin-plate smoothing spline (`scipy.interpolate.RBFInterpolator`)
  of the residuals, its smoothing chosen by k-fold cross-validation on the fitted points;
- the partition model's regional affine corrections (`partition_correction.PartitionCorrection`).

Either is wrapped in `OrthogonalCorrection`, which removes from it the least-squares combination
of the parametric model's own fields (d pixel / d parameter: focal length, principal point,
misalignment, distortion terms) at the fitted points. The correction is then orthogonal to every
column of the parametric fit's Jacobian, the joint normal matrix is block-diagonal, and the focal
length, principal point and misalignment, with their covariance, are exactly those of the
parametric fit: the correction cannot take a shift of the principal point or a change of scale.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import RBFInterpolator

# smoothing values tried (thin-plate kernel, coordinates over the half diagonal of the array)
SMOOTHING_GRID = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
SMOOTHING_FOLDS = 5
KERNEL = "thin_plate_spline"
FIELD_RCOND = 1e-8  # singular values of the equilibrated fields below this (relative) are cut
DIFF_STEP_MM = 1e-3  # finite-difference step of `jac_xy` (0.15 px at 6.6 um)


@dataclass(frozen=True)
class SmoothResidualField:
    """Thin-plate smoothing spline of residual displacements (mm) over ideal points (mm),
    coordinates scaled by `norm_mm`; `effective_params`: trace of its smoother matrix times 2
    (the number of parameters it is worth, both coordinates)."""

    interpolator: RBFInterpolator
    norm_mm: float
    smoothing: float
    effective_params: float
    cv_rms_mm: dict[float, float]

    def delta_mm(self, ideal_mm: np.ndarray) -> np.ndarray:
        """The spline's displacement (mm) at ideal points.

        Parameters
        ----------
        ideal_mm : array [n, 2]
            Ideal image points (mm) about the principal point.

        Returns
        -------
        array [n, 2]
            The correction (mm) to add to the parametric model's distorted point.
        """
        return self.interpolator(np.atleast_2d(ideal_mm) / self.norm_mm)

    @property
    def n_params(self) -> int:
        return int(round(self.effective_params))

    def to_dict(self) -> dict[str, Any]:
        """What the run file records of the spline.

        Returns
        -------
        dict
            JSON-ready fields: ``kind``, ``kernel``, ``smoothing``, ``effective_params`` and
            ``cv_rms_mm`` (cross-validated RMS in mm by smoothing value).
        """
        return {
            "kind": "thin-plate smoothing spline of the residuals",
            "kernel": KERNEL,
            "smoothing": self.smoothing,
            "effective_params": self.effective_params,
            "cv_rms_mm": {f"{k:g}": v for k, v in self.cv_rms_mm.items()},
        }


def fit_smooth_residuals(
    ideal_mm: np.ndarray, residual_mm: np.ndarray, norm_mm: float, seed: int = 0
) -> SmoothResidualField:
    """Smoothing spline of the residuals: the smoothing of `SMOOTHING_GRID` with the lowest
    `SMOOTHING_FOLDS`-fold cross-validated RMS (folds keyed by `seed`), refitted to all points.

    Parameters
    ----------
    ideal_mm : array [n, 2]
        Ideal image points (mm, about the principal point).
    residual_mm : array [n, 2]
        The correction wanted at each point (mm).
    norm_mm : float
        Normalisation radius of the coordinates (mm, the array's half diagonal).
    seed : int
        Seed of the folds.

    Returns
    -------
    SmoothResidualField
        The spline field (mm) of the chosen smoothing.
    """
    xy = np.asarray(ideal_mm, dtype=float) / norm_mm
    values = np.asarray(residual_mm, dtype=float)
    fold_of = np.random.default_rng(seed).permutation(len(xy)) % SMOOTHING_FOLDS
    cv = {}
    for smoothing in SMOOTHING_GRID:
        err = np.empty_like(values)
        for k in range(SMOOTHING_FOLDS):
            train, test = fold_of != k, fold_of == k
            rbf = RBFInterpolator(xy[train], values[train], kernel=KERNEL, smoothing=smoothing)
            err[test] = rbf(xy[test]) - values[test]
        cv[smoothing] = float(np.sqrt(np.mean(err**2)))
    best = min(cv, key=cv.get)
    # the smoother's trace: the spline of each unit vector, read back at its own point
    hat = RBFInterpolator(xy, np.eye(len(xy)), kernel=KERNEL, smoothing=best)(xy)
    return SmoothResidualField(
        RBFInterpolator(xy, values, kernel=KERNEL, smoothing=best),
        float(norm_mm),
        best,
        2.0 * float(np.trace(hat)),
        cv,
    )


@dataclass(frozen=True)
class OrthogonalCorrection:
    """`inner` (anything with ``delta_mm(ideal_mm)``, ``n_params`` and ``to_dict()``) minus the
    parametric model's fields ``fields_px(ideal_mm) -> [n, 2, p]`` (px per parameter unit)
    combined by `coefficients` [p], the least-squares fit of those fields to `inner` at the
    fitted points. Units: mm in, mm out; `pitch_mm` converts the fields."""

    inner: Any
    fields_px: Callable[[np.ndarray], np.ndarray]
    coefficients: np.ndarray
    pitch_mm: float

    @classmethod
    def fit(
        cls, inner: Any, fields_px: Callable, ideal_mm: np.ndarray, pitch_mm: float
    ) -> OrthogonalCorrection:
        """The part of `inner` orthogonal (at the points `ideal_mm`) to the model's fields.

        Parameters
        ----------
        inner : object
            The correction (`SmoothResidualField`, `PartitionCorrection`): ``delta_mm``,
            ``n_params``, ``to_dict``.
        fields_px : callable
            ``fields_px(ideal_mm [n, 2]) -> [n, 2, p]``: the model's d pixel / d parameter (px per
            parameter unit).
        ideal_mm : array [n, 2]
            The fitted points' ideal positions (mm).
        pitch_mm : float
            Pixel pitch (mm).

        Returns
        -------
        OrthogonalCorrection
            `inner` with the fields' least-squares combination at the points removed.
        """
        fields = fields_px(ideal_mm).reshape(2 * len(ideal_mm), -1)
        target_px = (inner.delta_mm(ideal_mm) / pitch_mm).ravel()
        # equilibrated columns, near-null combinations (principal point against mount) cut: they
        # image nothing at the points, and their huge coefficients would not cancel elsewhere.
        # The one deliberate rcond of the analysis (not `solve_least_squares`): this is a
        # projection that removes what the model can already image, not an estimate; a cut
        # direction changes the projection by less than FIELD_RCOND of the fields at the points
        norms = np.linalg.norm(fields, axis=0)
        norms[norms == 0] = 1.0
        scaled = np.linalg.lstsq(fields / norms, target_px, rcond=FIELD_RCOND)[0]
        return cls(inner, fields_px, scaled / norms, float(pitch_mm))

    def delta_mm(self, ideal_mm: np.ndarray) -> np.ndarray:
        """The correction (mm) at ideal points: `inner`'s minus the removed field combination.

        Parameters
        ----------
        ideal_mm : array [n, 2]
            Where to evaluate it: ideal points, mm.

        Returns
        -------
        array [n, 2]
            The correction (mm).
        """
        ideal_mm = np.atleast_2d(ideal_mm)
        removed_px = np.einsum("ncp,p->nc", self.fields_px(ideal_mm), self.coefficients)
        return self.inner.delta_mm(ideal_mm) - removed_px * self.pitch_mm

    def jac_xy(self, ideal_mm: np.ndarray) -> np.ndarray:
        """d delta / d ideal [n, 2, 2] by central differences (step `DIFF_STEP_MM`).

        Parameters
        ----------
        ideal_mm : array [n, 2]
            Ideal image points (mm).

        Returns
        -------
        array [n, 2, 2]
            ``[point, component, coordinate]`` derivatives (mm per mm).
        """
        ideal_mm = np.atleast_2d(ideal_mm)
        cols = []
        for axis in range(2):
            step = np.zeros(2)
            step[axis] = DIFF_STEP_MM
            diff = self.delta_mm(ideal_mm + step) - self.delta_mm(ideal_mm - step)
            cols.append(diff / (2.0 * DIFF_STEP_MM))
        return np.stack(cols, axis=-1)

    @property
    def n_params(self) -> int:
        return self.inner.n_params

    def to_dict(self) -> dict[str, Any]:
        """What the run file records: `inner`'s fields, marked orthogonal.

        Returns
        -------
        dict
            ``inner.to_dict()`` plus ``orthogonal_to_parametric_fields`` (True) and
            ``removed_field_coefficients`` [p] (parameter units).
        """
        return {
            **self.inner.to_dict(),
            "orthogonal_to_parametric_fields": True,
            "removed_field_coefficients": self.coefficients.tolist(),
        }
