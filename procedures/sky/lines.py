"""Per-line figures of the sky check: the attitude fit of one line's directions against the
catalog's, its residuals, eq. 13/14, the pooled figures, the radial trend and the coverage of
the stated sigmas. Directions are unit vectors [n, 3] in the station's sensor convention."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.analysis.metrics import angle_set_deviation, angular_distance_deviation_rad, quest

from .calibration import Calibration
from .places import ARCSEC_PER_RAD
from .results import AttitudeSigma, FrameFigures

SIGNIFICANT_SLOPE_SIGMAS = 4.0


@dataclass
class FrameStars:
    """The identified, unsaturated stars of one scored frame."""

    figures: FrameFigures
    xy_px: np.ndarray  # [n, 2] measured centroids, station convention
    sigma_px: np.ndarray  # [n, 2] centroid standard errors
    ids: np.ndarray  # [n] catalog ids
    mag: np.ndarray  # [n] catalog G magnitudes
    reference: np.ndarray  # [n, 3] where the frame saw each star (catalog + places)
    icrs: np.ndarray  # [n, 3] catalog directions at the epoch (ICRS)
    centroids: list = field(default_factory=list)  # every centroid as tetra3rs Centroids
    pinhole_solve: Any = None  # tetra3rs solve with the nominal pinhole (for self-calibration)
    aberration: bool = True  # the reference directions are apparent places
    lines_directions: dict[str, np.ndarray] = field(default_factory=dict)  # [n, 3] per line
    lines: dict[str, dict[str, Any]] = field(default_factory=dict)  # figures per line


def image_centre(cal: Calibration) -> np.ndarray:
    return np.array([(cal.width_px - 1) / 2.0, (cal.height_px - 1) / 2.0])


def classic_directions(cal: Calibration, xy: np.ndarray) -> np.ndarray:
    """Pinhole, nominal focal length (config), array centre; eq. 1."""
    f_px = cal.config.sensor.focal_length_mm / (cal.config.sensor.pixel_pitch_um * 1e-3)
    d = np.column_stack([-(xy - image_centre(cal)), np.full(len(xy), f_px)])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def fit_line(body: np.ndarray, reference: np.ndarray):
    """QUEST attitude (body ~ A @ reference), per-star residual components (arcsec, along the
    image x and y axes at each star) and the attitude sigma (arcsec)."""
    _, attitude = quest(body, reference)
    predicted = reference @ attitude.T
    # local image axes: increasing x / y moves the station's direction towards -s_x / -s_y
    ex = np.array([-1.0, 0.0, 0.0]) - body[:, :1] * body
    ex /= np.linalg.norm(ex, axis=1, keepdims=True)
    ey = np.cross(body, ex)
    ey *= np.sign(np.sum(ey * (np.array([0.0, -1.0, 0.0]) - body[:, 1:2] * body), axis=1))[:, None]
    delta = predicted - body
    comps = np.column_stack([np.sum(delta * ex, axis=1), np.sum(delta * ey, axis=1)])
    comps *= ARCSEC_PER_RAD
    n = len(body)
    dof = max(2 * n - 3, 1)
    s2 = float(np.sum(comps**2)) / dof / ARCSEC_PER_RAD**2
    info = sum(np.eye(3) - np.outer(b, b) for b in body)
    cov = s2 * np.linalg.inv(info)
    sigma = AttitudeSigma(
        float(np.sqrt((cov[0, 0] + cov[1, 1]) / 2.0) * ARCSEC_PER_RAD),
        float(np.sqrt(cov[2, 2]) * ARCSEC_PER_RAD),
    )
    return attitude, comps, sigma


def line_figures(body: np.ndarray, reference: np.ndarray) -> dict[str, Any]:
    attitude, comps, sigma = fit_line(body, reference)
    j = angle_set_deviation(body, reference)
    return {
        "attitude": attitude,
        "residual_arcsec": comps,
        "rms_arcsec": float(np.sqrt(np.mean(np.sum(comps**2, axis=1)))),
        "eq13_rad": angular_distance_deviation_rad(body, reference),
        "eq14_j": {"signed": j.signed, "absolute": j.absolute},
        "sigma": sigma,
    }


def pooled(frames: list[FrameStars], line: str) -> dict[str, Any]:
    scored = [f for f in frames if line in f.lines]
    if not scored:
        return {"rms": None, "eq13": None, "eq14": None, "frames": 0}
    comps = np.concatenate([f.lines[line]["residual_arcsec"] for f in scored])
    eq13 = np.array([f.lines[line]["eq13_rad"] for f in scored])
    j = np.array([[f.lines[line]["eq14_j"][k] for k in ("signed", "absolute")] for f in scored])
    return {
        "rms": float(np.sqrt(np.mean(np.sum(comps**2, axis=1)))),
        "eq13": float(np.sqrt(np.mean(eq13**2))),
        "eq14": {"signed": float(j[:, 0].mean()), "absolute": float(j[:, 1].mean())},
        "frames": len(scored),
        "stars": len(comps),
    }


def radial_trend(cal: Calibration, frames: list[FrameStars]) -> dict[str, Any]:
    """Radial residual component of the calibrated line against field radius: slope
    (arcsec per 1000 px), its standard error and whether it is significant (> 4 sigma)."""
    scored = [f for f in frames if "calibrated" in f.lines]
    if not scored:
        return {"slope_arcsec_per_kpx": None, "significant": False}
    centre = np.asarray(cal.data["principal_point_px"])
    xy = np.concatenate([f.xy_px for f in scored])
    comps = np.concatenate([f.lines["calibrated"]["residual_arcsec"] for f in scored])
    offset = xy - centre
    radius = np.linalg.norm(offset, axis=1)
    unit = offset / np.maximum(radius, 1e-9)[:, None]
    radial = np.sum(comps * unit, axis=1)
    if len(radial) < 3:
        return {"slope_arcsec_per_kpx": None, "significant": False}
    design = np.column_stack([radius / 1000.0, np.ones_like(radius)])
    coef, *_ = np.linalg.lstsq(design, radial, rcond=None)
    resid = radial - design @ coef
    s2 = float(resid @ resid) / max(len(radial) - 2, 1)
    cov = s2 * np.linalg.inv(design.T @ design)
    slope, slope_sigma = float(coef[0]), float(np.sqrt(cov[0, 0]))
    significant = abs(slope) > SIGNIFICANT_SLOPE_SIGMAS * slope_sigma
    scale = cal.plate_scale_arcsec_px
    return {
        "slope_arcsec_per_kpx": slope,
        "slope_sigma_arcsec_per_kpx": slope_sigma,
        "significant": bool(significant),
        # a radial residual growing with radius is a plate-scale (focal-length) error
        "plate_scale_error_relative": slope / 1000.0 / scale,
        "cause": "focal length / temperature (plate scale differs from the lab's)"
        if significant
        else "",
        "stars": len(radial),
    }


def coverage(cal: Calibration, frames: list[FrameStars]) -> tuple[dict[str, Any], float | None]:
    """Stated direction sigma (map) and the coverage of each calibrated residual component by
    the combined sigma (centroid sigma x plate scale, plus the map's), over all scored frames."""
    scored = [f for f in frames if "calibrated" in f.lines]
    if not scored:
        return {"median": None, "max": None, "centroid_median": None}, None
    xy = np.concatenate([f.xy_px for f in scored])
    map_sigma = cal.map_sigma_arcsec(xy)
    centroid_sigma = np.concatenate([f.sigma_px for f in scored]) * cal.plate_scale_arcsec_px
    combined = np.hypot(centroid_sigma, map_sigma[:, None])
    comps = np.concatenate([f.lines["calibrated"]["residual_arcsec"] for f in scored])
    finite = np.isfinite(combined) & np.isfinite(comps)
    coverage = float(np.mean(np.abs(comps[finite]) <= combined[finite])) if finite.any() else None
    stated = {
        "median": float(np.median(map_sigma)),
        "max": float(np.max(map_sigma)),
        "centroid_median": float(np.nanmedian(centroid_sigma)),
        "combined_median": float(np.nanmedian(combined)),
        "meaning": "per image axis, 1 sigma: map (fit covariance through the map + plate-scale "
        "uncertainty incl. model-selection spread) and centroid standard error",
    }
    return stated, coverage
