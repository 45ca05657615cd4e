"""Principal point by the image-plane rotation method (He et al. section 3.1 and 5).

The sensor rolls about the platform's own Z axis near the boresight (`geometry.body_roll_pose`;
a plain W move does not move the image because the lab Z axis is the star direction). Each star
then traces a circle about the image of the roll axis; fitting circles to the rings of points
gives that centre. The roll axis is off the boresight by the mounting misalignment, so the centre
is off the principal point by about f times the misalignment
(`geometry.roll_axis_image_offset_px`: 0.05 deg at f = 51.5 mm is 6.8 px at 6.59 um). Radial
distortion about the principal point keeps circles about the principal point circular;
decentring distortion and the misalignment offset bend them slightly, so rings close to the
centre give the least biased result (the paper used the 20 nearest rings).

Circle fits: algebraic (Kasa) for a start, then geometric least squares on the distances, with
standard errors from the Jacobian scaled by the residual variance. Points are (x, y) pixels [n, 2].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from station.analysis.geometry import roll_axis_image_offset_px
from station.analysis.linear_solve import solve_least_squares
from station.errors import AnalysisError

_CIRCLE_ACQUIRE = "the points are collinear or coincident: check the rings (roll more widely)"


class _CentreSigma:
    """The centre's standard uncertainty (x, y) px of a fit whose covariance starts (cx, cy)."""

    covariance: np.ndarray

    @property
    def centre_sigma_px(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance)[:2])


@dataclass(frozen=True)
class CircleFit(_CentreSigma):
    """A fitted circle: centre (x, y) px, radius px, covariance over (cx, cy, r), residual RMS."""

    centre_px: np.ndarray
    radius_px: float
    covariance: np.ndarray
    rms_px: float
    n_points: int

    @property
    def radius_sigma_px(self) -> float:
        return float(np.sqrt(self.covariance[2, 2]))


@dataclass(frozen=True)
class ConcentricFit(_CentreSigma):
    """Common centre of several rings, one radius per ring; covariance over (cx, cy, r_1..r_K)."""

    centre_px: np.ndarray
    radii_px: np.ndarray
    covariance: np.ndarray
    rms_px: float
    n_points: int


def _points(points: np.ndarray) -> np.ndarray:
    p = np.atleast_2d(np.asarray(points, dtype=float))
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise AnalysisError(f"a circle needs at least 3 points [n, 2]; got shape {p.shape}.")
    return p


def fit_circle_kasa(points: np.ndarray) -> CircleFit:
    """Algebraic (Kasa) circle fit: least squares on ``x^2 + y^2 + D x + E y + F = 0``.

    Biased towards smaller radii for short arcs; use `fit_circle` for the final answer. The
    covariance is the geometric one evaluated at the Kasa solution.

    Parameters
    ----------
    points : array [n, 2]
        Points ``(x, y)`` in px, n >= 3.

    Returns
    -------
    CircleFit
        Centre (px), radius (px), covariance over (cx, cy, r) (px^2), residual RMS (px).

    Raises
    ------
    AnalysisError
        Fewer than 3 points, or points that are collinear or coincident.
    """
    p = _points(points)
    a = np.column_stack([p, np.ones(len(p))])
    rhs = -(p**2).sum(axis=1)
    d, e, f = solve_least_squares(
        a, rhs, "a circle through the points", _CIRCLE_ACQUIRE, ["D", "E", "F"]
    ).coef
    centre = np.array([-d / 2.0, -e / 2.0])
    r2 = centre @ centre - f
    if r2 <= 0:
        raise AnalysisError(
            "points do not lie on a circle (collinear or coincident); check the rings."
        )
    return _geometric_summary(p, centre, float(np.sqrt(r2)))


def _geometric_summary(p: np.ndarray, centre: np.ndarray, radius: float) -> CircleFit:
    diff = p - centre
    dist = np.linalg.norm(diff, axis=1)
    resid = dist - radius
    jac = np.column_stack([-diff / dist[:, None], -np.ones(len(p))])
    s2 = float(resid @ resid) / max(len(p) - 3, 1)
    fit = solve_least_squares(jac, resid, "the circle's covariance", _CIRCLE_ACQUIRE)
    cov = fit.normal_inverse * s2
    return CircleFit(centre, radius, cov, float(np.sqrt(np.mean(resid**2))), len(p))


def fit_circle(points: np.ndarray, max_iter: int = 50) -> CircleFit:
    """Geometric circle fit (Gauss-Newton on point-to-circle distances), Kasa start.

    Parameters
    ----------
    points : array [n, 2]
        Points ``(x, y)`` in px, n >= 3.
    max_iter : int
        Most Gauss-Newton steps (stops when a step is below 1e-12 of the radius).

    Returns
    -------
    CircleFit
        Centre (px), radius (px), covariance over (cx, cy, r) scaled by the residual variance
        (px^2), residual RMS (px).
    """
    p = _points(points)
    start = fit_circle_kasa(p)
    centre, radius = start.centre_px.copy(), start.radius_px
    for _ in range(max_iter):
        diff = p - centre
        dist = np.linalg.norm(diff, axis=1)
        jac = np.column_stack([-diff / dist[:, None], -np.ones(len(p))])
        step = solve_least_squares(
            jac, -(dist - radius), "the geometric circle fit", _CIRCLE_ACQUIRE
        ).coef
        centre, radius = centre + step[:2], radius + step[2]
        if np.max(np.abs(step)) < 1e-12 * max(radius, 1.0):
            break
    return _geometric_summary(p, centre, float(radius))


def fit_concentric_circles(rings: Sequence[np.ndarray], max_iter: int = 50) -> ConcentricFit:
    """Joint geometric fit of one common centre and one radius per ring.

    Parameters
    ----------
    rings : sequence of arrays [n_k, 2]
        The points (px) of each ring.
    max_iter : int
        Most Gauss-Newton steps.

    Returns
    -------
    ConcentricFit
        Centre (2,) px, radii [K] px, covariance over (cx, cy, r_1..r_K), RMS residual (px).
    """
    rings = [_points(r) for r in rings]
    if not rings:
        raise AnalysisError("no rings given; acquire at least one roll sequence.")
    starts = [fit_circle_kasa(r) for r in rings]
    centre = np.mean([s.centre_px for s in starts], axis=0)
    radii = np.array([s.radius_px for s in starts])
    pts = np.concatenate(rings)
    ring_of = np.concatenate([np.full(len(r), k) for k, r in enumerate(rings)])
    k_rings = len(rings)
    for _ in range(max_iter):
        jac, resid = _concentric_system(pts, ring_of, k_rings, centre, radii)
        step = solve_least_squares(jac, -resid, "the concentric circle fit", _CIRCLE_ACQUIRE).coef
        centre, radii = centre + step[:2], radii + step[2:]
        if np.max(np.abs(step)) < 1e-12 * max(radii.max(), 1.0):
            break
    jac, resid = _concentric_system(pts, ring_of, k_rings, centre, radii)
    s2 = float(resid @ resid) / max(len(pts) - 2 - k_rings, 1)
    cov = (
        solve_least_squares(
            jac, resid, "the concentric circles' covariance", _CIRCLE_ACQUIRE
        ).normal_inverse
        * s2
    )
    return ConcentricFit(centre, radii, cov, float(np.sqrt(np.mean(resid**2))), len(pts))


def _concentric_system(pts, ring_of, k_rings, centre, radii):
    diff = pts - centre
    dist = np.linalg.norm(diff, axis=1)
    resid = dist - radii[ring_of]
    jac = np.zeros((len(pts), 2 + k_rings))
    jac[:, :2] = -diff / dist[:, None]
    jac[np.arange(len(pts)), 2 + ring_of] = -1.0
    return jac, resid


@dataclass(frozen=True)
class RotationMethodResult:
    """Roll centre (image of the roll axis) and, with a known misalignment, the principal point."""

    roll_centre_px: np.ndarray
    roll_centre_sigma_px: np.ndarray
    principal_point_px: np.ndarray
    axis_offset_px: np.ndarray
    fit: ConcentricFit


def rotation_method(
    rings: Sequence[np.ndarray],
    misalignment_deg: tuple[float, float, float] | None = None,
    focal_mm: float | None = None,
    pitch_um: float | None = None,
) -> RotationMethodResult:
    """Principal point from star rings traced by rolling the sensor about the platform Z axis.

    Parameters
    ----------
    rings : sequence of arrays [n_k, 2]
        The star's image points (px) of each roll ring.
    misalignment_deg : (float, float, float) or None
        Mounting misalignment (u, v, w deg); with `focal_mm` (mm) and `pitch_um` (um) the centre
        is moved back by `geometry.roll_axis_image_offset_px`.
    focal_mm, pitch_um : float or None
        Focal length (mm) and pixel pitch (um), with `misalignment_deg`.

    Returns
    -------
    RotationMethodResult
        Roll centre and its sigma (px), principal point (px; the roll centre itself without a
        misalignment estimate, an error of about f times the misalignment), axis offset (px).
    """
    fit = fit_concentric_circles(rings)
    offset = np.zeros(2)
    if misalignment_deg is not None:
        if focal_mm is None or pitch_um is None:
            raise AnalysisError(
                "the axis offset needs focal_mm and pitch_um with misalignment_deg."
            )
        offset = roll_axis_image_offset_px(misalignment_deg, focal_mm, pitch_um)
    return RotationMethodResult(
        fit.centre_px, fit.centre_sigma_px, fit.centre_px - offset, offset, fit
    )


def circle_method_bias_px(
    project: Callable[[np.ndarray], np.ndarray], ring_directions: Sequence[np.ndarray]
) -> np.ndarray:
    """Systematic error (x, y) px of the roll-circle centre under the projection `project`
    (nominal platform-frame unit directions [n, 3] -> pixels [n, 2], e.g. a fitted camera
    model's ``project_nominal``): the common centre of circles fitted to the noise-free images
    of each ring's star directions [n_k, 3], minus the image of the roll axis (platform +Z).

    The rings are conics, not circles, once the roll axis is not normal to the detector, and
    asymmetric distortion (prism, tilt, decentring) bends them further; this is the centre's
    error those effects cause on this plan, as far as `project` describes the lens.

    Parameters
    ----------
    project : callable
        Nominal platform-frame unit directions [n, 3] -> pixels [n, 2] (px).
    ring_directions : sequence of array [n_k, 3]
        Each ring's star directions, at least 3 per ring.

    Returns
    -------
    array [2]
        Fitted centre minus the roll-axis image ``(dx, dy)`` in px.
    """
    rings = [project(np.asarray(d, dtype=float)) for d in ring_directions]
    axis_px = project(np.array([[0.0, 0.0, 1.0]]))[0]
    return fit_concentric_circles(rings).centre_px - axis_px
