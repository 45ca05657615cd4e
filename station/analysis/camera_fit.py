"""The fit of a camera model (`camera_models`) jointly with the mounting misalignment.

The fit takes (reference direction, measured pixel) pairs; the reference directions are
*nominal*: the sensor-frame directions the stage poses give with no misalignment. The sensor sits
on the stage with an unknown small rotation ``M`` (3 angles, fitted unless
``fit_misalignment=False``), so the true direction is ``M.T @ s_nominal``. Option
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
that cannot be fitted raises `FitFailed`; `camera_selection.select_model` drops it with the
reason and goes on. An externally measured mounting attitude (`camera_prior.MountingPrior`)
enters as three prior rows.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from station.analysis import geometry
from station.analysis.camera_identifiability import identifiability
from station.analysis.camera_models import MODEL_NAMES, CameraModelFit, FitFailed, SensorGeometry
from station.analysis.camera_prior import ARCSEC_DEG, MountingPrior
from station.analysis.distortion_models import (
    BrownDistortion,
    PolynomialDistortion,
    ZernikeDistortion,
)
from station.analysis.partition_correction import fit_partition_correction
from station.analysis.residual_correction import OrthogonalCorrection, fit_smooth_residuals
from station.errors import AnalysisError

# p1, p2 jointly within 3 sigma of 0: chi-square (2 dof) below its 99.73 % point, -2 ln(0.0027).
# A lens without decentring then has p3 freed in 0.27 % of noise draws, and a decentring under
# this bound makes the p3 term (p3 r^2 times it) smaller than the noise anyway.
P3_DECENTRING_CHI2 = 11.8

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


def _misalignment_matrix(m_rad: np.ndarray) -> np.ndarray:
    return geometry.rotation_uvw(*np.degrees(m_rad))


def as_nominal_directions(references: Any) -> np.ndarray:
    """Nominal directions of the fit's references.

    Parameters
    ----------
    references : array [n, 3] or sequence of dict
        Unit vectors (sensor frame for M = I), or stage poses (dicts with U, V, W in deg).

    Returns
    -------
    array [n, 3]
        Unit directions; `AnalysisError` for a wrong shape or vectors that are not unit.
    """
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


@dataclass(frozen=True)
class _FitSetup:
    """What every parametric solve of one `fit_camera_model` call shares (its arguments, checked:
    nominal directions [n, 3], pixels [n, 2], the principal point held fixed or None)."""

    name: str
    s_nom: np.ndarray
    pixels: np.ndarray
    sensor: SensorGeometry
    fit_misalignment: bool
    pixel_sigma_px: float | None
    fixed_pp: np.ndarray | None
    mounting_prior: MountingPrior | None
    options: dict[str, Any]

    @property
    def sigma(self) -> float:
        """The pixel rows' scale: the given centroid noise (px), else 1."""
        return 1.0 if self.pixel_sigma_px is None else float(self.pixel_sigma_px)

    @property
    def n_rows(self) -> int:
        return 2 * len(self.s_nom)


def fit_camera_model(
    name: str,
    references: Any,
    pixels: np.ndarray,
    sensor: SensorGeometry,
    fit_misalignment: bool = True,
    pixel_sigma_px: float | None = None,
    principal_point_px: tuple[float, float] | None = None,
    mounting_prior: MountingPrior | None = None,
    **options: Any,
) -> CameraModelFit:
    """Fit camera model `name` to (reference direction, measured pixel) pairs.

    Parameters
    ----------
    name : str
        One of `MODEL_NAMES`.
    references : array [n, 3] or sequence of dict
        Nominal directions (unit vectors in the sensor frame for M = I), or stage poses (dicts
        with U, V, W in deg).
    pixels : array [n, 2]
        Measured centroids (x, y) in px.
    sensor : SensorGeometry
        Pixel pitch, array size and the nominal focal length the fit starts from.
    fit_misalignment : bool
        Fit the mounting rotation (3 angles); False holds it at 0.
    pixel_sigma_px : float or None
        Known centroid noise per coordinate (px); None scales the covariance by the residual
        variance.
    principal_point_px : (float, float) or None
        Hold the principal point fixed at this absolute pixel (e.g. from the rotation method)
        instead of fitting it.
    mounting_prior : MountingPrior or None
        An externally measured misalignment and its uncertainty: three prior rows, weighted by
        the pixel scatter of a first fit when `pixel_sigma_px` is not given (so that the prior
        keeps its stated sigma under the residual-variance scaling).
    **options
        brown/partition ``fit_p3`` (True); polynomial ``order`` (3), ``radial_order`` (0: none;
        5: adds the radial field ``(x, y) r^4``, see `PolynomialDistortion`); zernike ``n_max``
        (7), ``m_max`` (3); partition ``grid`` (4), ``merge_tol_px`` (0.05), ``min_points`` (12;
        the regional corrections are made orthogonal to the brown fit's fields, so f, pp, mount
        and their covariance are the brown fit's); every model but partition
        ``residual_spline`` (False: a smoothing spline of the residuals on top, orthogonal to the
        model's fields, `station.analysis.residual_correction`). With ``fit_p3`` the brown p3 is
        still fixed where the data do not determine it (`fixed_parameters`).

    Returns
    -------
    CameraModelFit
        Parameters (mm, px, deg), covariance, residuals [n, 2] px, identifiability. Raises
        `FitFailed` if the fit does not converge or there are too few points for the parameters.
    """
    s_nom = as_nominal_directions(references)
    pixels = np.atleast_2d(np.asarray(pixels, dtype=float))
    if pixels.shape != (len(s_nom), 2):
        raise AnalysisError(
            f"pixels must be [n, 2] with one row per direction ({len(s_nom)}); got {pixels.shape}."
        )
    fixed_pp = None if principal_point_px is None else np.asarray(principal_point_px, dtype=float)
    if mounting_prior is not None and not fit_misalignment:
        raise AnalysisError("a mounting prior needs fit_misalignment=True (it constrains it).")
    setup = _FitSetup(
        name, s_nom, pixels, sensor, fit_misalignment, pixel_sigma_px, fixed_pp, mounting_prior,
        options,
    )  # fmt: skip
    tilt_terms = not fit_misalignment or mounting_prior is not None
    distortion = _distortion_for(name, sensor.half_diagonal_mm, tilt_terms, options)
    if isinstance(distortion, BrownDistortion) and distortion.fit_p3:
        fit = _brown_p3_if_determined(lambda d: _solve(setup, d))
    else:
        fit = _solve(setup, distortion)
    if name == "partition":
        return _add_partition(fit, setup)
    if options.get("residual_spline"):
        ideal = _ideal_mm(fit, s_nom)
        spline = fit_smooth_residuals(
            ideal, fit.residuals_px * -sensor.pitch_mm, sensor.half_diagonal_mm
        )
        return _with_correction(fit, spline, ideal, s_nom, pixels)
    return fit


def _solve(setup: _FitSetup, distortion) -> CameraModelFit:
    """The parametric fit of `setup` with the distortion field `distortion`."""
    _require_points(setup, distortion)
    problem = _Problem(
        setup.s_nom,
        setup.pixels,
        setup.sensor.pitch_mm,
        distortion,
        setup.fixed_pp,
        setup.fit_misalignment,
        setup.sigma,
    )
    theta, prior_scatter = _solve_with_prior(setup, problem, _start(setup, distortion))
    return _fit_result(setup, problem, distortion, theta, prior_scatter)


def _require_points(setup: _FitSetup, distortion) -> None:
    """`FitFailed` unless the points outnumber the free parameters (two rows per point)."""
    n_free = 1 + (2 if setup.fixed_pp is None else 0) + (3 if setup.fit_misalignment else 0)
    n_free += distortion.n_params
    if setup.n_rows <= n_free:
        raise FitFailed(
            f"{setup.name} needs more than {n_free / 2:.0f} control points ({n_free} parameters); "
            f"got {len(setup.s_nom)}. Add poses to the plan."
        )


def _start(setup: _FitSetup, distortion) -> np.ndarray:
    """The starting parameter vector: the nominal focal length, the array centre, the prior's
    mounting (the fit without its rows is degenerate) or none, no distortion."""
    theta0 = [setup.sensor.focal_length_mm]
    if setup.fixed_pp is None:
        theta0 += list(geometry.array_centre_px(setup.sensor.width_px, setup.sensor.height_px))
    if setup.fit_misalignment:
        prior = setup.mounting_prior
        prior_deg = (0.0,) * 3 if prior is None else prior.attitude_deg
        theta0 += np.radians(prior_deg).tolist()
    theta0 += [0.0] * distortion.n_params
    return np.array(theta0)


def _solve_with_prior(setup: _FitSetup, problem: _Problem, theta0: np.ndarray):
    """Solution of `problem` and the pixel scatter its prior rows are weighted by (None without a
    prior). With a prior: first with provisional prior rows as if the pixel scatter were 1 (px,
    or the given sigma): without them the first solve is degenerate along pp against mounting
    against the tilt-like fields and may not converge (polynomial4, zernike); then with the
    rows weighted by that solution's scatter."""
    prior, focal_mm = setup.mounting_prior, setup.sensor.focal_length_mm
    if prior is None:
        return _solve_lm(problem, theta0, setup.name, focal_mm), None
    m_prior_rad = np.radians(np.asarray(prior.attitude_deg))
    sigma_rad = np.radians(prior.sigma_arcsec * ARCSEC_DEG)
    problem.prior = (m_prior_rad, 1.0 / sigma_rad)
    theta = _solve_lm(problem, theta0, setup.name, focal_mm)
    resid = problem.residuals(theta)[: setup.n_rows]
    scatter = np.sqrt(resid @ resid / max(setup.n_rows - len(theta), 1))
    scatter = 1.0 if setup.pixel_sigma_px is not None else scatter
    problem.prior = (m_prior_rad, scatter / sigma_rad)
    return _solve_lm(problem, theta, setup.name, focal_mm), scatter


def _fit_result(setup: _FitSetup, problem: _Problem, distortion, theta, prior_scatter):
    """The `CameraModelFit` of the solution `theta`: covariance from the information of the pixel
    rows (by the residual variance, or the given sigma) and of the prior rows (by the prior's own
    sigma), in the parameters' units (mm, px, deg, the distortion terms' units)."""
    n_rows = setup.n_rows
    jac = problem.jacobian(theta)
    pixel_resid = problem.residuals(theta)[:n_rows]
    dof = max(n_rows - len(theta), 1)
    scale2 = float(pixel_resid @ pixel_resid / dof) if setup.pixel_sigma_px is None else 1.0
    jac[:n_rows] /= np.sqrt(scale2)
    if prior_scatter is not None:
        jac[n_rows:] /= prior_scatter
    cov = _covariance(jac, 1.0)
    f, c, m, d = problem.split(theta)
    names = ["focal_mm"] + (["cx_px", "cy_px"] if setup.fixed_pp is None else [])
    names += ["m_u_deg", "m_v_deg", "m_w_deg"] if setup.fit_misalignment else []
    names += distortion.names
    units = np.ones(len(theta))
    if setup.fit_misalignment:
        i0 = names.index("m_u_deg")
        units[i0 : i0 + 3] = np.degrees(1.0)
    cov = cov * np.outer(units, units)
    params = {"focal_mm": float(f), "cx_px": float(c[0]), "cy_px": float(c[1])}
    params.update(zip(("m_u_deg", "m_v_deg", "m_w_deg"), np.degrees(m).tolist(), strict=True))
    params.update(zip(distortion.names, np.asarray(d, dtype=float).tolist(), strict=True))
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return CameraModelFit(
        name=setup.name,
        params=params,
        param_names=names,
        covariance=cov,
        param_sigma=dict(zip(names, sig.tolist(), strict=True)),
        residuals_px=pixel_resid.reshape(-1, 2) * setup.sigma,
        pitch_um=setup.sensor.pixel_pitch_um,
        width_px=setup.sensor.width_px,
        height_px=setup.sensor.height_px,
        options=dict(setup.options, fit_misalignment=setup.fit_misalignment),
        distortion=distortion,
        distortion_params=np.asarray(d, dtype=float),
        identifiability=identifiability(cov, names, jac),
        mounting_prior=setup.mounting_prior,
    )


def _solve_lm(problem: _Problem, theta0: np.ndarray, name: str, focal_mm: float):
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
            f"the {name} fit did not converge ({sol.message}); check the nominal focal length "
            f"({focal_mm} mm), the pitch and that pixels match the directions."
        )
    return sol.x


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


def _add_partition(fit: CameraModelFit, setup: _FitSetup) -> CameraModelFit:
    """Second stage of the partition model: per-region affine corrections of the brown
    residuals, made orthogonal to the brown fit's fields (so they take no shift of the principal
    point, change of scale or turn of the mount: f and pp are the brown fit's)."""
    s_nom, options = setup.s_nom, setup.options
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
        sigma_mm=None if setup.pixel_sigma_px is None else setup.sigma * fit.pitch_mm,
    )
    return _with_correction(fit, regional, ideal, s_nom, setup.pixels)
