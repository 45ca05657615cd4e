"""Camera models of a star sensor: what a fitted model is and does.

A model maps a direction in the sensor frame to a pixel (docs/architecture.md): pinhole after
He et al. eq. 1 (``x_mm = -f s_x / s_z``), then *distorted = ideal + delta(ideal)* in mm about the
principal point, then ``x_px = cx + x_mm / pitch_mm``. The sensor sits on the stage with an
unknown small rotation ``M`` (3 angles), so the true direction is ``M.T @ s_nominal``.

Models (`MODEL_NAMES`): ``pinhole`` (focal length, principal point), ``brown`` (eq. 8),
``polynomial`` (eq. 9, ``order`` 3-5), ``zernike`` (eq. 10-11, ``n_max``, ``m_max``) and
``partition`` (section 3.2.4: a global brown model plus a grid of regions with their own affine
correction, similar neighbours merged). In every model the linear part is the pinhole's, so
`focal_mm` and `principal_point_px` mean the same (see `distortion_models`). A model-free
correction (the partition's regions, a residual spline) only adds to the pixel -> direction map
(`residual_correction.OrthogonalCorrection`).

The fit is `camera_fit.fit_camera_model`, the choice among models
`camera_selection.select_model`, what the data determine `camera_identifiability`, an external
mounting attitude `camera_prior.MountingPrior`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.analysis import geometry
from station.analysis.camera_prior import MountingPrior
from station.analysis.partition_correction import PartitionCorrection
from station.analysis.residual_correction import OrthogonalCorrection
from station.errors import AnalysisError

MODEL_NAMES = ("pinhole", "brown", "polynomial", "zernike", "partition")


class FitFailed(AnalysisError):
    """A camera model could not be fitted to these data (no convergence, too few points)."""


@dataclass(frozen=True)
class SensorGeometry:
    """The image sensor a camera model maps onto, and the focal length a fit starts from.

    Attributes
    ----------
    pixel_pitch_um : float
        Pixel pitch (um, square pixels).
    width_px, height_px : int
        Size of the pixel array (px).
    focal_length_mm : float
        Nominal focal length (mm): the fits' starting value, not a result.
    """

    pixel_pitch_um: float
    width_px: int
    height_px: int
    focal_length_mm: float

    @property
    def pitch_mm(self) -> float:
        return self.pixel_pitch_um * 1e-3

    @property
    def half_diagonal_mm(self) -> float:
        """Half the array's diagonal (mm): the distortion fields' normalisation radius."""
        return 0.5 * np.hypot(self.width_px, self.height_px) * self.pitch_mm


@dataclass(frozen=True)
class DistortionGrid:
    """Distortion look-up table on a grid of measured pixel positions.

    ``ideal_px = measured_px + correction`` at node ``[row j, col i]`` = ``(x_px[i], y_px[j])``;
    the ideal pixel is the pinhole image ``cx + x_mm / pitch_mm`` of the same direction.
    """

    x_px: np.ndarray
    y_px: np.ndarray
    correction_x_px: np.ndarray
    correction_y_px: np.ndarray


@dataclass
class CameraModelFit:
    """A fitted camera model. Units: mm, px, deg; arrays [n, 2] pixels and [n, 3] directions.

    `params` holds every fitted parameter by name (``focal_mm``, ``cx_px``, ``cy_px``,
    ``m_u_deg``, ``m_v_deg``, ``m_w_deg``, then the distortion terms in mm units); `covariance`
    is over `param_names` in the same order and units. A principal point or misalignment held
    fixed appears in `params` but not in `param_names`. `fixed_parameters`: distortion terms
    held at 0 because the data do not determine them, ``{name: reason}``. With a model-free
    `correction`, `residuals_px` are the corrected model's and `parametric_residuals_px` those of
    the parametric part, whose residual variance scales `covariance`.
    """

    name: str
    params: dict[str, float]
    param_names: list[str]
    covariance: np.ndarray
    param_sigma: dict[str, float]
    residuals_px: np.ndarray
    pitch_um: float
    width_px: int
    height_px: int
    options: dict[str, Any]
    distortion: Any = field(repr=False)
    distortion_params: np.ndarray = field(repr=False)
    correction: OrthogonalCorrection | None = field(default=None, repr=False)
    parametric_residuals_px: np.ndarray | None = field(default=None, repr=False)
    fixed_parameters: dict[str, str] = field(default_factory=dict)
    identifiability: dict[str, Any] = field(default_factory=dict)
    mounting_prior: MountingPrior | None = None

    @property
    def partition(self) -> PartitionCorrection | None:
        """The partition model's regional corrections (before their orthogonalisation)."""
        inner = None if self.correction is None else self.correction.inner
        return inner if isinstance(inner, PartitionCorrection) else None

    @property
    def focal_mm(self) -> float:
        return self.params["focal_mm"]

    @property
    def focal_sigma_mm(self) -> float:
        return self.param_sigma.get("focal_mm", 0.0)

    @property
    def principal_point_px(self) -> np.ndarray:
        return np.array([self.params["cx_px"], self.params["cy_px"]])

    @property
    def principal_point_sigma_px(self) -> np.ndarray:
        return np.array([self.param_sigma.get("cx_px", 0.0), self.param_sigma.get("cy_px", 0.0)])

    @property
    def misalignment_deg(self) -> np.ndarray:
        return np.array([self.params[k] for k in ("m_u_deg", "m_v_deg", "m_w_deg")])

    @property
    def misalignment_sigma_deg(self) -> np.ndarray:
        return np.array([self.param_sigma.get(k, 0.0) for k in ("m_u_deg", "m_v_deg", "m_w_deg")])

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_px**2)))

    @property
    def covariance_residuals_px(self) -> np.ndarray:
        """The residuals [n, 2] px whose variance scales `covariance` (the parametric part's)."""
        if self.parametric_residuals_px is None:
            return self.residuals_px
        return self.parametric_residuals_px

    @property
    def n_points(self) -> int:
        return len(self.residuals_px)

    @property
    def pitch_mm(self) -> float:
        return self.pitch_um * 1e-3

    # -- forward and inverse ---------------------------------------------------------------
    def distort_mm(self, ideal_mm: np.ndarray) -> np.ndarray:
        """Distorted points [n, 2] mm of ideal points [n, 2] mm (about the principal point).

        Parameters
        ----------
        ideal_mm : array [n, 2]
            Ideal (pinhole) image points (mm) about the principal point.

        Returns
        -------
        array [n, 2]
            ``ideal + delta(ideal)`` (mm), with the model-free correction if the fit has one.
        """
        ideal_mm = np.atleast_2d(np.asarray(ideal_mm, dtype=float))
        out = ideal_mm + self.distortion.delta(ideal_mm, self.distortion_params)
        if self.correction is not None:
            out = out + self.correction.delta_mm(ideal_mm)
        return out

    def _distort_jac_xy(self, ideal_mm: np.ndarray) -> np.ndarray:
        jac = np.eye(2) + self.distortion.jac_xy(ideal_mm, self.distortion_params)
        if self.correction is not None:
            jac = jac + self.correction.jac_xy(ideal_mm)
        return jac

    def undistort_mm(self, distorted_mm: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Ideal points [n, 2] mm whose distorted image is `distorted_mm` [n, 2] (Newton).

        Parameters
        ----------
        distorted_mm : array [n, 2]
            Distorted image points (mm) about the principal point.
        iterations : int
            Most Newton steps; stops earlier once the distortion residual is below 1e-12 mm.

        Returns
        -------
        array [n, 2]
            The ideal points (mm): the inverse of `distort_mm`.
        """
        target = np.atleast_2d(np.asarray(distorted_mm, dtype=float))
        ideal = target.copy()
        for _ in range(iterations):
            err = self.distort_mm(ideal) - target
            ideal = ideal - np.linalg.solve(self._distort_jac_xy(ideal), err[..., None])[..., 0]
            if np.max(np.abs(err)) < 1e-12:
                break
        return ideal

    def project(self, directions_sensor: np.ndarray) -> np.ndarray:
        """Pixels [n, 2] of directions [n, 3] in the sensor frame.

        Parameters
        ----------
        directions_sensor : array [n, 3]
            Directions in the (misaligned) sensor frame, ``s_z > 0``.

        Returns
        -------
        array [n, 2]
            Model pixels ``(x, y)`` in px (pixel centres at integers).
        """
        ideal = geometry.direction_to_ideal_mm(directions_sensor, self.focal_mm)
        return self.principal_point_px + self.distort_mm(ideal) / self.pitch_mm

    def project_nominal(self, directions_nominal: np.ndarray) -> np.ndarray:
        """Pixels [n, 2] of nominal (stage, M = I) directions [n, 3], applying the misalignment.

        Parameters
        ----------
        directions_nominal : array [n, 3]
            Directions as the stage poses give them with M = I.

        Returns
        -------
        array [n, 2]
            Model pixels ``(x, y)`` in px.
        """
        return self.project(geometry.apply_misalignment(directions_nominal, self.misalignment_deg))

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Pinhole-equivalent pixels [n, 2] (distortion removed) of measured pixels [n, 2].

        Parameters
        ----------
        pixels : array [n, 2]
            Measured points ``(x, y)`` in px.

        Returns
        -------
        array [n, 2]
            The pinhole image ``cx + x_ideal_mm / pitch`` of the same directions (px).
        """
        dist_mm = geometry.pixels_to_mm(pixels, self.principal_point_px, self.pitch_um)
        return self.principal_point_px + self.undistort_mm(dist_mm) / self.pitch_mm

    def inverse(self, pixels: np.ndarray, nominal: bool = False) -> np.ndarray:
        """Unit directions [n, 3] of measured pixels [n, 2]: sensor frame (eq. 1), or the nominal
        stage frame (misalignment removed) with ``nominal=True``.

        Parameters
        ----------
        pixels : array [n, 2]
            Measured points ``(x, y)`` in px.
        nominal : bool
            Rotate the directions into the nominal stage frame by the fitted misalignment.

        Returns
        -------
        array [n, 3]
            Unit directions.
        """
        dist_mm = geometry.pixels_to_mm(pixels, self.principal_point_px, self.pitch_um)
        w = geometry.ideal_mm_to_direction(self.undistort_mm(dist_mm), self.focal_mm)
        return w @ geometry.rotation_uvw(*self.misalignment_deg).T if nominal else w

    # -- exports ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: parameters, standard errors, covariance, residual RMS.

        Returns
        -------
        dict
            Plain floats and lists: ``params`` and ``param_sigma`` by name (mm, px, deg),
            ``covariance`` over ``param_names``, ``focal_mm``, ``principal_point_px``,
            ``misalignment_deg`` and their sigmas, ``rms_px``, the sensor size, the correction, the
            fixed parameters, identifiability and the mounting prior (None if none).
        """
        return {
            "model": self.name,
            "options": dict(self.options),
            "params": {k: float(v) for k, v in self.params.items()},
            "param_sigma": {k: float(v) for k, v in self.param_sigma.items()},
            "param_names": list(self.param_names),
            "covariance": self.covariance.tolist(),
            "focal_mm": self.focal_mm,
            "focal_sigma_mm": self.focal_sigma_mm,
            "principal_point_px": self.principal_point_px.tolist(),
            "principal_point_sigma_px": self.principal_point_sigma_px.tolist(),
            "misalignment_deg": self.misalignment_deg.tolist(),
            "misalignment_sigma_deg": self.misalignment_sigma_deg.tolist(),
            "rms_px": self.rms_px,
            "n_points": self.n_points,
            "pitch_um": self.pitch_um,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "correction": None if self.correction is None else self.correction.to_dict(),
            "fixed_parameters": dict(self.fixed_parameters),
            "identifiability": dict(self.identifiability),
            "mounting_prior": self.mounting_prior and self.mounting_prior.to_dict(),
        }

    def opencv(self, max_p3_error_px: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV camera matrix K (3 x 3) and distortion ``(k1, k2, p1, p2, k3)``.

        Object points must be in OpenCV's camera frame, ``geometry.to_opencv_frame(s)``. With
        ``x' = X / Z`` the station's ``x_mm = f x'``, so the mapping is exact for pinhole and for
        brown without p3: ``fx = fy = f / pitch``, ``k1_cv = k1 f^2``, ``k2_cv = k2 f^4``,
        ``k3_cv = k3 f^6``, ``p1_cv = f p2`` and ``p2_cv = f p1`` (swapped). OpenCV has no p3: it
        is dropped, which is allowed only if it moves no point of the array by more than
        `max_p3_error_px`. Other models raise `AnalysisError`: use `lookup_grid` for them.

        Parameters
        ----------
        max_p3_error_px : float
            Largest shift (px) that dropping p3 may cause at the array's corners.

        Returns
        -------
        K : array [3, 3]
            Camera matrix in px (``fx = fy``, ``cx``, ``cy``).
        dist : array [5]
            OpenCV's ``(k1, k2, p1, p2, k3)`` (dimensionless); zeros for pinhole.
        """
        if self.name not in ("pinhole", "brown") or self.correction is not None:
            label = self.name + (" with a residual correction" if self.correction else "")
            raise AnalysisError(
                f"the {label} model has no OpenCV form; export its lookup_grid() instead."
            )
        f = self.focal_mm
        cx, cy = self.principal_point_px
        k = np.array([[f / self.pitch_mm, 0.0, cx], [0.0, f / self.pitch_mm, cy], [0.0, 0.0, 1.0]])
        if self.name == "pinhole":
            return k, np.zeros(5)
        k1, k2, k3, p1, p2, p3 = self.distortion.coefficients(self.distortion_params)
        r2_max = float(np.sum(self._half_size_mm() ** 2))
        p3_px = abs(p3) * r2_max * (abs(p1) + abs(p2)) * 3.0 * r2_max / self.pitch_mm
        if p3_px > max_p3_error_px:
            raise AnalysisError(
                f"dropping p3 = {p3:.3g} mm^-2 would move corner points by up to {p3_px:.3g} px "
                f"(> {max_p3_error_px} px); refit with fit_p3=False for an OpenCV export."
            )
        dist = np.array([k1 * f**2, k2 * f**4, f * p2, f * p1, k3 * f**6])
        return k, dist

    def _half_size_mm(self) -> np.ndarray:
        return np.array([self.width_px, self.height_px]) * 0.5 * self.pitch_mm

    def lookup_grid(self, n: int = 33) -> DistortionGrid:
        """Correction LUT on an n x n grid of measured pixels spanning the whole array.

        Parameters
        ----------
        n : int
            Nodes per axis, from pixel 0 to ``W - 1`` (``H - 1``).

        Returns
        -------
        DistortionGrid
            Node positions (px) and ``ideal - measured`` corrections [n, n] (px) at ``[row, col]``.
        """
        xs = np.linspace(0.0, self.width_px - 1.0, n)
        ys = np.linspace(0.0, self.height_px - 1.0, n)
        gx, gy = np.meshgrid(xs, ys)
        measured = np.column_stack([gx.ravel(), gy.ravel()])
        corr = self.undistort(measured) - measured
        return DistortionGrid(xs, ys, corr[:, 0].reshape(n, n), corr[:, 1].reshape(n, n))
