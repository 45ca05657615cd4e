"""Camera models of a star sensor, fitted jointly with the mounting misalignment.

A model maps a direction in the sensor frame to a pixel (docs/architecture.md): pinhole after
He et al. eq. 1 (``x_mm = -f s_x / s_z``), then *distorted = ideal + delta(ideal)* in mm about the
principal point, then ``x_px = cx + x_mm / pitch_mm``. The fit takes (reference direction,
measured pixel) pairs; the reference directions are *nominal*: the sensor-frame directions the
stage poses give with no misalignment. The sensor sits on the stage with an unknown small
rotation ``M`` (3 angles, fitted unless ``fit_misalignment=False``), so the true direction is
``M.T @ s_nominal``.

Models (`MODEL_NAMES`): ``pinhole`` (focal length, principal point), ``brown`` (eq. 8),
``polynomial`` (eq. 9, ``order`` 3-5), ``zernike`` (eq. 10-11, ``n_max``, ``m_max``) and
``partition`` (section 3.2.4: a global brown model plus a grid of regions with their own affine
correction, similar neighbours merged). In every model the linear part is the pinhole's, so
`focal_mm` and `principal_point_px` mean the same (see `distortion_models`). Option
``residual_spline`` adds a smoothing spline of the residuals (candidates ``<model>+spline``). The
partition's regional corrections and the spline are model-free and could take any shift of the
principal point or change of scale; both are made orthogonal to the parametric model's own fields
at the fitted points (`residual_correction.OrthogonalCorrection`), so the parameter split and its
covariance are the parametric fit's and the correction only adds to the pixel -> direction map.

Parameter standard errors come from the Jacobian at the solution, scaled by the residual variance
or by a given pixel sigma. Residual RMS values are per coordinate: ``sqrt(mean(residuals**2))``.

Parameters the data do not determine are fixed and listed in `CameraModelFit.fixed_parameters`
with the reason: the brown p3 multiplies the decentring p1, p2, so when the data show no
decentring (p1, p2 jointly within 3 sigma of 0 in a fit without p3) p3 is fixed at 0. A model
that cannot be fitted raises `FitFailed`; `select_model` drops it with the reason and goes on.

Identifiability (`CameraModelFit.identifiability`): the parameter correlations, the condition
number of the column-equilibrated normal matrix and its near-null direction. The principal point
and the misalignment image almost alike (a pp shift of d px and a turn of d pitch / f), so the
split between them is weakly determined by the star data (docs/results.md). An externally
measured mounting attitude (`MountingPrior`, e.g. theodolite on the alignment cube) enters the
fit as three prior rows ``(m - m_prior) / sigma`` and separates them; the polynomial and Zernike
models then keep their tilt-like quadratic fields (a tilted detector's keystone), which without
the prior belong to the misalignment.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from station.analysis import geometry
from station.analysis.distortion_models import (
    BrownDistortion,
    PartitionCorrection,
    PolynomialDistortion,
    ZernikeDistortion,
    fit_partition_correction,
)
from station.analysis.residual_correction import OrthogonalCorrection, fit_smooth_residuals
from station.errors import AnalysisError

MODEL_NAMES = ("pinhole", "brown", "polynomial", "zernike", "partition")
# p1, p2 jointly within 3 sigma of 0: chi-square (2 dof) below its 99.73 % point, -2 ln(0.0027).
# A lens without decentring then has p3 freed in 0.27 % of noise draws, and a decentring under
# this bound makes the p3 term (p3 r^2 times it) smaller than the noise anyway.
P3_DECENTRING_CHI2 = 11.8
DEGENERATE_CORRELATION = 0.99  # |rho| above this between two parameters: flagged as degenerate
NEAR_NULL_CONDITION = 1e8  # condition number of the equilibrated normal matrix flagged near-null
NULL_COMPONENT = 0.1  # components of the near-null direction listed (equilibrated units)
ARCSEC_DEG = 1.0 / 3600.0


class FitFailed(AnalysisError):
    """A camera model could not be fitted to these data (no convergence, too few points)."""


_GX = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_GY = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
_GZ = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


class _NoDistortion:
    """The pinhole's empty distortion field."""

    names: list[str] = []
    n_params = 0

    def delta(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        return np.zeros_like(xy_mm)

    def jac_params(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        return np.zeros((len(xy_mm), 2, 0))

    def jac_xy(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        return np.zeros((len(xy_mm), 2, 2))


def _distortion_for(name: str, norm_mm: float, tilt_terms: bool, options: dict):
    """The distortion field of model `name` (the partition's global part is brown); `tilt_terms`:
    the polynomial and Zernike models keep the tilt-like quadratic fields (the misalignment is
    not fitted, or a mounting prior separates them from it)."""
    if name == "pinhole":
        return _NoDistortion()
    if name in ("brown", "partition"):
        return BrownDistortion(fit_p3=bool(options.get("fit_p3", True)))
    if name == "polynomial":
        return PolynomialDistortion(
            int(options.get("order", 3)),
            norm_mm,
            tilt_terms,
            int(options.get("radial_order", 0)),
        )
    if name == "zernike":
        return ZernikeDistortion(
            norm_mm, int(options.get("n_max", 7)), int(options.get("m_max", 3)), tilt_terms
        )
    raise AnalysisError(f"unknown camera model {name!r}; choose one of {', '.join(MODEL_NAMES)}.")


@dataclass(frozen=True)
class MountingPrior:
    """Externally measured mounting attitude: (u, v, w) deg in the misalignment convention of the
    camera models, with a standard uncertainty `sigma_arcsec` per angle."""

    attitude_deg: tuple[float, float, float]
    sigma_arcsec: float

    def __post_init__(self) -> None:
        if len(self.attitude_deg) != 3 or not np.all(np.isfinite(self.attitude_deg)):
            raise AnalysisError(
                f"mounting prior: the attitude needs 3 finite angles (u, v, w deg); "
                f"got {self.attitude_deg}."
            )
        if not (self.sigma_arcsec > 0 and np.isfinite(self.sigma_arcsec)):
            raise AnalysisError(
                f"mounting prior: the uncertainty must be > 0 arcsec; got {self.sigma_arcsec}."
            )

    @classmethod
    def parse(cls, text: str) -> MountingPrior:
        """From ``"u,v,w;sigma_arcsec"`` (deg; arcsec), the form of ``-p mounting_prior=...``."""
        try:
            angles, sigma = text.split(";")
            u, v, w = (float(a) for a in angles.split(","))
            return cls((u, v, w), float(sigma))
        except ValueError:
            raise AnalysisError(
                f"mounting_prior {text!r}: write it as u,v,w;sigma_arcsec (deg; arcsec), "
                "e.g. -p mounting_prior='0.05,-0.03,0.2;5'."
            ) from None

    def to_dict(self) -> dict[str, Any]:
        return {"attitude_deg": list(self.attitude_deg), "sigma_arcsec": self.sigma_arcsec}


def _misalignment_matrix(m_rad: np.ndarray) -> np.ndarray:
    return geometry.rotation_uvw(*np.degrees(m_rad))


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
        """Distorted points [n, 2] mm of ideal points [n, 2] mm (about the principal point)."""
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
        """Ideal points [n, 2] mm whose distorted image is `distorted_mm` [n, 2] (Newton)."""
        target = np.atleast_2d(np.asarray(distorted_mm, dtype=float))
        ideal = target.copy()
        for _ in range(iterations):
            err = self.distort_mm(ideal) - target
            ideal = ideal - np.linalg.solve(self._distort_jac_xy(ideal), err[..., None])[..., 0]
            if np.max(np.abs(err)) < 1e-12:
                break
        return ideal

    def project(self, directions_sensor: np.ndarray) -> np.ndarray:
        """Pixels [n, 2] of directions [n, 3] in the sensor frame."""
        ideal = geometry.direction_to_ideal_mm(directions_sensor, self.focal_mm)
        return self.principal_point_px + self.distort_mm(ideal) / self.pitch_mm

    def project_nominal(self, directions_nominal: np.ndarray) -> np.ndarray:
        """Pixels [n, 2] of nominal (stage, M = I) directions [n, 3], applying the misalignment."""
        return self.project(geometry.apply_misalignment(directions_nominal, self.misalignment_deg))

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Pinhole-equivalent pixels [n, 2] (distortion removed) of measured pixels [n, 2]."""
        dist_mm = geometry.pixels_to_mm(pixels, self.principal_point_px, self.pitch_um)
        return self.principal_point_px + self.undistort_mm(dist_mm) / self.pitch_mm

    def inverse(self, pixels: np.ndarray, nominal: bool = False) -> np.ndarray:
        """Unit directions [n, 3] of measured pixels [n, 2]: sensor frame (eq. 1), or the nominal
        stage frame (misalignment removed) with ``nominal=True``."""
        dist_mm = geometry.pixels_to_mm(pixels, self.principal_point_px, self.pitch_um)
        w = geometry.ideal_mm_to_direction(self.undistort_mm(dist_mm), self.focal_mm)
        return w @ geometry.rotation_uvw(*self.misalignment_deg).T if nominal else w

    # -- exports ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: parameters, standard errors, covariance, residual RMS."""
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
        """Correction LUT on an n x n grid of measured pixels spanning the whole array."""
        xs = np.linspace(0.0, self.width_px - 1.0, n)
        ys = np.linspace(0.0, self.height_px - 1.0, n)
        gx, gy = np.meshgrid(xs, ys)
        measured = np.column_stack([gx.ravel(), gy.ravel()])
        corr = self.undistort(measured) - measured
        return DistortionGrid(xs, ys, corr[:, 0].reshape(n, n), corr[:, 1].reshape(n, n))


def _as_nominal_directions(references: Any) -> np.ndarray:
    """Nominal directions [n, 3] from an array of unit vectors or a sequence of pose dicts."""
    if isinstance(references, np.ndarray) or (
        isinstance(references, Sequence) and references and not isinstance(references[0], Mapping)
    ):
        s = np.atleast_2d(np.asarray(references, dtype=float))
        if s.ndim != 2 or s.shape[1] != 3:
            raise AnalysisError(f"directions must be an array [n, 3]; got shape {s.shape}.")
        norms = np.linalg.norm(s, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            raise AnalysisError(
                "reference directions must be unit vectors; to pass stage poses use dicts with "
                "U, V, W, or convert with geometry.star_directions_sensor(poses)."
            )
        return s
    return geometry.star_directions_sensor(list(references))


class _Problem:
    """Residuals and Jacobian of the joint fit, parameter vector
    ``[f_mm, (cx_px, cy_px), (m_u, m_v, m_w rad), distortion...]``."""

    def __init__(self, s_nom, pixels, pitch_mm, distortion, fixed_pp, fit_mis, sigma, prior=None):
        self.s_nom, self.pixels, self.pitch_mm = s_nom, pixels, pitch_mm
        self.dist, self.fixed_pp, self.fit_mis, self.sigma = distortion, fixed_pp, fit_mis, sigma
        # prior: (m_prior rad (3,), weight 1 / rad): rows (m - m_prior) * weight after the pixels
        self.prior = prior

    def split(self, theta: np.ndarray):
        i = 1
        f = theta[0]
        if self.fixed_pp is None:
            c = theta[1:3]
            i = 3
        else:
            c = self.fixed_pp
        if self.fit_mis:
            m = theta[i : i + 3]
            i += 3
        else:
            m = np.zeros(3)
        return f, c, m, theta[i:]

    def _parts(self, theta):
        f, c, m, d = self.split(theta)
        mat = _misalignment_matrix(m)
        s = self.s_nom @ mat
        ideal = -f * s[:, :2] / s[:, 2:3]
        return f, c, m, d, mat, s, ideal

    def residuals(self, theta):
        f, c, m, d, mat, s, ideal = self._parts(theta)
        pred = c + (ideal + self.dist.delta(ideal, d)) / self.pitch_mm
        rows = ((pred - self.pixels) / self.sigma).ravel()
        if self.prior is None:
            return rows
        return np.concatenate([rows, (m - self.prior[0]) * self.prior[1]])

    def jacobian(self, theta):
        f, c, m, d, mat, s, ideal = self._parts(theta)
        n = len(s)
        dmat = np.eye(2) + self.dist.jac_xy(ideal, d)
        cols = [np.einsum("nij,nj->ni", dmat, ideal / f)[..., None]]
        if self.fixed_pp is None:
            cols.append(np.broadcast_to(np.eye(2) * self.pitch_mm, (n, 2, 2)))
        if self.fit_mis:
            sz = s[:, 2]
            dideal_ds = np.zeros((n, 2, 3))
            dideal_ds[:, 0, 0] = -f / sz
            dideal_ds[:, 0, 2] = f * s[:, 0] / sz**2
            dideal_ds[:, 1, 1] = -f / sz
            dideal_ds[:, 1, 2] = f * s[:, 1] / sz**2
            rx = geometry.rot_x(np.degrees(m[0]))
            ry = geometry.rot_y(np.degrees(m[1]))
            rz = geometry.rot_z(np.degrees(m[2]))
            dms = [mat @ _GX, rz @ ry @ _GY @ rx, _GZ @ mat]
            ds = np.stack([self.s_nom @ dm for dm in dms], axis=-1)  # [n, 3, 3 params]
            cols.append(np.einsum("nij,njk,nkp->nip", dmat, dideal_ds, ds))
        cols.append(self.dist.jac_params(ideal, d))
        jac = np.concatenate(cols, axis=2) / self.pitch_mm
        jac = jac.reshape(2 * n, -1) / self.sigma
        if self.prior is None:
            return jac
        rows = np.zeros((3, jac.shape[1]))
        i0 = 1 if self.fixed_pp is not None else 3
        rows[:, i0 : i0 + 3] = np.diag(np.broadcast_to(self.prior[1], 3))
        return np.vstack([jac, rows])


def _covariance(jac: np.ndarray, scale2: float) -> np.ndarray:
    """``scale2 * (J^T J)^+`` with column equilibration (pseudo-inverse of a normalised matrix)."""
    norms = np.linalg.norm(jac, axis=0)
    norms[norms == 0] = 1.0
    jn = jac / norms
    return scale2 * np.linalg.pinv(jn.T @ jn, rcond=1e-13) / np.outer(norms, norms)


def fit_camera_model(
    name: str,
    references: Any,
    pixels: np.ndarray,
    pitch_um: float,
    width_px: int,
    height_px: int,
    focal_guess_mm: float,
    fit_misalignment: bool = True,
    pixel_sigma_px: float | None = None,
    principal_point_px: tuple[float, float] | None = None,
    mounting_prior: MountingPrior | None = None,
    **options: Any,
) -> CameraModelFit:
    """Fit camera model `name` to (reference direction, measured pixel) pairs.

    `references`: nominal directions [n, 3] (unit vectors in the sensor frame for M = I) or a
    sequence of stage poses (dicts with U, V, W deg). `pixels`: measured centroids [n, 2].
    `principal_point_px`: hold the principal point fixed at this absolute pixel (e.g. from the
    rotation method) instead of fitting it. `pixel_sigma_px`: known centroid noise per
    coordinate; without it the covariance is scaled by the residual variance.
    `mounting_prior`: an externally measured misalignment and its uncertainty, added as three
    prior rows (weighted by the pixel scatter of a first fit with provisional prior rows when
    `pixel_sigma_px` is not given, so that the prior keeps its stated sigma under the
    residual-variance scaling).
    Options: brown/partition ``fit_p3`` (True); polynomial ``order`` (3), ``radial_order`` (0:
    none; 5: adds the radial field ``(x, y) r^4``, see `PolynomialDistortion`); zernike
    ``n_max`` (7), ``m_max`` (3); partition ``grid`` (4), ``merge_tol_px`` (0.05),
    ``min_points`` (12; the regional corrections are made orthogonal to the brown fit's fields,
    so f, pp, mount and their covariance are the brown fit's); every model but partition
    ``residual_spline`` (False: a smoothing spline of the residuals on top, orthogonal to the
    model's fields, `station.analysis.residual_correction`). With ``fit_p3``
    the brown p3 is still fixed where the data do not determine it (`fixed_parameters`). Raises
    `FitFailed` if the fit does not converge or there are too few points for the parameters.
    """
    s_nom = _as_nominal_directions(references)
    pixels = np.atleast_2d(np.asarray(pixels, dtype=float))
    if pixels.shape != (len(s_nom), 2):
        raise AnalysisError(
            f"pixels must be [n, 2] with one row per direction ({len(s_nom)}); got {pixels.shape}."
        )
    pitch_mm = pitch_um * 1e-3
    norm_mm = 0.5 * np.hypot(width_px, height_px) * pitch_mm
    fixed_pp = None if principal_point_px is None else np.asarray(principal_point_px, dtype=float)
    sigma = 1.0 if pixel_sigma_px is None else float(pixel_sigma_px)
    if mounting_prior is not None and not fit_misalignment:
        raise AnalysisError("a mounting prior needs fit_misalignment=True (it constrains it).")

    def solve(distortion) -> CameraModelFit:
        n_free = 1 + (2 if fixed_pp is None else 0) + (3 if fit_misalignment else 0)
        n_free += distortion.n_params
        if 2 * len(s_nom) <= n_free:
            raise FitFailed(
                f"{name} needs more than {n_free / 2:.0f} control points ({n_free} parameters); "
                f"got {len(s_nom)}. Add poses to the plan."
            )
        problem = _Problem(s_nom, pixels, pitch_mm, distortion, fixed_pp, fit_misalignment, sigma)
        theta0 = [focal_guess_mm]
        if fixed_pp is None:
            theta0 += list(geometry.array_centre_px(width_px, height_px))
        if fit_misalignment:  # from the prior: the fit without its rows is degenerate
            prior_deg = (0.0,) * 3 if mounting_prior is None else mounting_prior.attitude_deg
            theta0 += np.radians(prior_deg).tolist()
        theta0 += [0.0] * distortion.n_params
        n_rows = 2 * len(s_nom)
        if mounting_prior is not None:
            # provisional prior rows as if the pixel scatter were 1 (px, or the given sigma):
            # without them the first solve is degenerate along pp against mounting against the
            # tilt-like fields and may not converge (polynomial4, zernike)
            m_prior_rad = np.radians(np.asarray(mounting_prior.attitude_deg))
            sigma_rad = np.radians(mounting_prior.sigma_arcsec * ARCSEC_DEG)
            problem.prior = (m_prior_rad, 1.0 / sigma_rad)
        theta = _solve_lm(problem, np.array(theta0), name, focal_guess_mm)
        if mounting_prior is not None:
            resid = problem.residuals(theta)[:n_rows]
            scatter = np.sqrt(resid @ resid / max(n_rows - len(theta), 1))
            scatter = 1.0 if pixel_sigma_px is not None else scatter
            problem.prior = (m_prior_rad, scatter / sigma_rad)
            theta = _solve_lm(problem, theta, name, focal_guess_mm)
        jac = problem.jacobian(theta)
        pixel_resid = problem.residuals(theta)[:n_rows]
        dof = max(n_rows - len(theta), 1)
        scale2 = float(pixel_resid @ pixel_resid / dof) if pixel_sigma_px is None else 1.0
        # information: pixel rows by the residual variance, prior rows by the prior's own sigma
        jac[:n_rows] /= np.sqrt(scale2)
        if mounting_prior is not None:
            jac[n_rows:] /= scatter
        cov = _covariance(jac, 1.0)
        f, c, m, d = problem.split(theta)
        names = ["focal_mm"] + (["cx_px", "cy_px"] if fixed_pp is None else [])
        names += ["m_u_deg", "m_v_deg", "m_w_deg"] if fit_misalignment else []
        names += distortion.names
        units = np.ones(len(theta))
        if fit_misalignment:
            i0 = names.index("m_u_deg")
            units[i0 : i0 + 3] = np.degrees(1.0)
        cov = cov * np.outer(units, units)
        params = {"focal_mm": float(f), "cx_px": float(c[0]), "cy_px": float(c[1])}
        params.update(zip(("m_u_deg", "m_v_deg", "m_w_deg"), np.degrees(m).tolist(), strict=True))
        params.update(zip(distortion.names, np.asarray(d, dtype=float).tolist(), strict=True))
        sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        return CameraModelFit(
            name=name,
            params=params,
            param_names=names,
            covariance=cov,
            param_sigma=dict(zip(names, sig.tolist(), strict=True)),
            residuals_px=pixel_resid.reshape(-1, 2) * sigma,
            pitch_um=pitch_um,
            width_px=width_px,
            height_px=height_px,
            options=dict(options, fit_misalignment=fit_misalignment),
            distortion=distortion,
            distortion_params=np.asarray(d, dtype=float),
            identifiability=identifiability(cov, names, jac),
            mounting_prior=mounting_prior,
        )

    tilt_terms = not fit_misalignment or mounting_prior is not None
    distortion = _distortion_for(name, norm_mm, tilt_terms, options)
    if isinstance(distortion, BrownDistortion) and distortion.fit_p3:
        fit = _brown_p3_if_determined(solve)
    else:
        fit = solve(distortion)
    if name == "partition":
        fit = _add_partition(fit, s_nom, pixels, sigma, pixel_sigma_px, options)
    elif options.get("residual_spline"):
        ideal = _ideal_mm(fit, s_nom)
        spline = fit_smooth_residuals(ideal, fit.residuals_px * -pitch_mm, norm_mm)
        fit = _with_correction(fit, spline, ideal, s_nom, pixels)
    return fit


def _solve_lm(problem: _Problem, theta0: np.ndarray, name: str, focal_guess_mm: float):
    """Levenberg-Marquardt solution of `problem` from `theta0`; `FitFailed` if it fails."""
    sol = least_squares(
        problem.residuals,
        theta0,
        jac=problem.jacobian,
        method="lm",
        x_scale="jac",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
        max_nfev=200,
    )
    if sol.status <= 0 or not np.all(np.isfinite(sol.fun)):
        raise FitFailed(
            f"the {name} fit did not converge ({sol.message}); check focal_guess_mm "
            f"({focal_guess_mm} mm), the pitch and that pixels match the directions."
        )
    return sol.x


def identifiability(cov: np.ndarray, names: list[str], jac: np.ndarray) -> dict[str, Any]:
    """What the data determine of a fit: `correlation` (over `names`), `degenerate_pairs`
    (|rho| > `DEGENERATE_CORRELATION`), the largest |rho| between the principal point and the
    misalignment, the `condition_number` of the column-equilibrated normal matrix ``J^T J`` and
    its `near_null_direction` (unit eigenvector of the smallest eigenvalue, components above
    `NULL_COMPONENT` by name, in equilibrated units: each column of J scaled to norm 1)."""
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


def _brown_p3_if_determined(solve) -> CameraModelFit:
    """Brown fit with p3 free only where the data determine it (see the module docstring):
    `solve(distortion)` is fitted without p3 first; p3 is freed if that fit's (p1, p2) differ
    from 0 by more than 3 sigma jointly, and stays fixed at 0 if the fit with it fails."""
    probe = solve(BrownDistortion(fit_p3=False))
    i = [probe.param_names.index(k) for k in ("p1", "p2")]
    p = np.array([probe.params["p1"], probe.params["p2"]])
    chi2 = float(p @ np.linalg.pinv(probe.covariance[np.ix_(i, i)]) @ p)
    if chi2 < P3_DECENTRING_CHI2:
        probe.fixed_parameters = {
            "p3": f"undetermined: decentring p1, p2 within 3 sigma of 0 (chi-square "
            f"{chi2:.3g} < {P3_DECENTRING_CHI2}, 2 dof); fixed at 0"
        }
        return probe
    try:
        return solve(BrownDistortion(fit_p3=True))
    except FitFailed as error:
        probe.fixed_parameters = {"p3": f"fixed at 0: the fit with p3 free failed ({error})"}
        return probe


def _ideal_mm(fit: CameraModelFit, s_nom: np.ndarray) -> np.ndarray:
    """Ideal image points [n, 2] mm of nominal directions under `fit`'s mount and focal length."""
    s = geometry.apply_misalignment(s_nom, fit.misalignment_deg)
    return geometry.direction_to_ideal_mm(s, fit.focal_mm)


def _parametric_fields(fit: CameraModelFit):
    """``fields(ideal_mm) -> [n, 2, p]``: d pixel / d parameter of `fit`'s parametric part at
    ideal points (mm), over `fit.param_names` in the fit's internal units (mm, px, rad, the
    distortion terms' units): the columns of its Jacobian, at any point of the field."""
    fixed_pp = None if "cx_px" in fit.param_names else fit.principal_point_px
    fit_mis = "m_u_deg" in fit.param_names
    theta = [fit.focal_mm] + ([] if fixed_pp is not None else fit.principal_point_px.tolist())
    theta += np.radians(fit.misalignment_deg).tolist() if fit_mis else []
    theta = np.array(theta + fit.distortion_params.tolist())
    mat = _misalignment_matrix(np.radians(fit.misalignment_deg))

    def fields(ideal_mm: np.ndarray) -> np.ndarray:
        s_nom = geometry.ideal_mm_to_direction(ideal_mm, fit.focal_mm) @ mat.T
        problem = _Problem(s_nom, None, fit.pitch_mm, fit.distortion, fixed_pp, fit_mis, sigma=1.0)
        return problem.jacobian(theta).reshape(len(s_nom), 2, -1)

    return fields


def _with_correction(fit, inner, ideal_mm, s_nom, pixels) -> CameraModelFit:
    """`fit` with the model-free correction `inner` added, made orthogonal to the fit's own
    fields at the fitted points (`OrthogonalCorrection`): the parameters and their covariance
    stay the parametric fit's; the residuals become those of the corrected model."""
    fit.correction = OrthogonalCorrection.fit(
        inner, _parametric_fields(fit), ideal_mm, fit.pitch_mm
    )
    fit.parametric_residuals_px = fit.residuals_px
    fit.residuals_px = fit.project_nominal(s_nom) - pixels
    return fit


def _add_partition(fit, s_nom, pixels, sigma, pixel_sigma_px, options) -> CameraModelFit:
    """Second stage of the partition model: per-region affine corrections of the brown
    residuals, made orthogonal to the brown fit's fields (so they take no shift of the principal
    point, change of scale or turn of the mount: f and pp are the brown fit's)."""
    ideal = _ideal_mm(fit, s_nom)
    half = fit._half_size_mm()
    centre_mm = geometry.array_centre_px(fit.width_px, fit.height_px) - fit.principal_point_px
    centre_mm = centre_mm * fit.pitch_mm
    regional = fit_partition_correction(
        ideal,
        fit.residuals_px * -fit.pitch_mm,
        bounds_mm=(centre_mm - half, centre_mm + half),
        grid=int(options.get("grid", 4)),
        merge_tol_mm=float(options.get("merge_tol_px", 0.05)) * fit.pitch_mm,
        min_points=int(options.get("min_points", 12)),
        sigma_mm=None if pixel_sigma_px is None else sigma * fit.pitch_mm,
    )
    return _with_correction(fit, regional, ideal, s_nom, pixels)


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
        always among them."""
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
        estimate of the bias between the two models, 0 where they agree within their noise."""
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
    pitch_um: float,
    width_px: int,
    height_px: int,
    focal_guess_mm: float,
    candidates: Sequence[tuple[str, str, dict[str, Any]]] = DEFAULT_CANDIDATES,
    folds: int = 5,
    seed: int = 0,
    fit_misalignment: bool = True,
    mounting_prior: MountingPrior | None = None,
) -> ModelSelection:
    """K-fold cross-validation of camera models; the pick has the fewest parameters among the
    candidates without ``radial_order`` whose held-out RMS ties with the lowest
    (`_simplest_of_the_tie`: within `EQUALLY_GOOD_SIGMAS` of its standard uncertainty), or is
    that model plus higher radial terms if they tie (`_with_radial_terms`): a radial extension
    (polynomial3r5) never competes on its own, so a lens that brown describes keeps brown. A
    candidate with ``residual_spline`` replaces that pick only if it beats it beyond a tie
    (`_with_residual_spline`). `ModelSelection.tie` records the tie (`TIE_RULE`).

    `candidates`: (label, model name, options) triples. Folds are a random split keyed by `seed`;
    the held-out RMS is per coordinate over all points, each predicted by the fit without its fold.
    A candidate whose fit fails on any fold or on all points is dropped with the reason; raises
    `AnalysisError` only if every candidate is dropped. Every fit uses `mounting_prior`.
    """
    s_nom = _as_nominal_directions(references)
    pixels = np.atleast_2d(np.asarray(pixels, dtype=float))
    if folds < 2 or folds > len(s_nom):
        raise AnalysisError(f"folds must be between 2 and the number of points; got {folds}.")
    fold_of = np.random.default_rng(seed).permutation(len(s_nom)) % folds
    scores, dropped = [], {}
    for label, name, opts in candidates:
        heldout = np.empty_like(pixels)
        n_params = 0
        try:
            for k in range(folds):
                train, test = fold_of != k, fold_of == k
                fit = fit_camera_model(
                    name,
                    s_nom[train],
                    pixels[train],
                    pitch_um,
                    width_px,
                    height_px,
                    focal_guess_mm,
                    fit_misalignment=fit_misalignment,
                    mounting_prior=mounting_prior,
                    **opts,
                )
                heldout[test] = fit.project_nominal(s_nom[test]) - pixels[test]
                n_params = len(fit.param_names) + (
                    0 if fit.correction is None else fit.correction.n_params
                )
            full = fit_camera_model(
                name,
                s_nom,
                pixels,
                pitch_um,
                width_px,
                height_px,
                focal_guess_mm,
                fit_misalignment=fit_misalignment,
                mounting_prior=mounting_prior,
                **opts,
            )
        except FitFailed as error:
            dropped[label] = str(error)
            continue
        heldout_rms_px = float(np.sqrt(np.mean(heldout**2)))
        scores.append(
            ModelScore(
                label,
                name,
                dict(opts),
                n_params,
                full.rms_px,
                heldout_rms_px,
                dict(full.fixed_parameters),
                heldout.size,
                full.focal_mm,
                tuple(full.principal_point_px.tolist()),
                tuple(full.misalignment_deg.tolist()),
                full.focal_sigma_mm,
                tuple(full.principal_point_sigma_px.tolist()),
            )
        )
    if not scores:
        reasons = "; ".join(f"{label}: {reason}" for label, reason in dropped.items())
        raise AnalysisError(f"no camera model could be fitted ({reasons}).")
    # a candidate with radial_order extends its base model and is picked only as that extension;
    # one with a residual spline only if it beats the parametric pick beyond a tie
    parametric = [s for s in scores if not s.options.get("residual_spline")] or scores
    plain = [s for s in parametric if not s.options.get("radial_order")] or parametric
    simplest, tie = _simplest_of_the_tie(plain)
    best = _with_radial_terms(simplest, parametric)
    chosen = _with_residual_spline(best, scores)
    tie["chosen"] = chosen.label
    return ModelSelection(scores, chosen.label, dropped, tie)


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
    tied = sorted(
        (s for s in plain if s.heldout_rms_px <= limit), key=lambda s: s.heldout_rms_px
    )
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
    selection: ModelSelection, label: str, references: Any, pixels: np.ndarray, **geometry: Any
) -> CameraModelFit:
    """Fit of candidate `label` of `selection` (or of a model name not among the candidates)
    to all points; `geometry`: the keyword arguments of `fit_camera_model`. A dropped candidate
    or a failed fit raises `AnalysisError` naming the model and the reason."""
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
        return fit_camera_model(name, references, pixels, **geometry, **options)
    except FitFailed as error:
        raise AnalysisError(
            f"camera model {label!r} cannot be fitted to this run: {error} To go on, {advice}."
        ) from error
