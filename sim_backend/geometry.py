"""Star geometry of the simulated bench (docs/architecture.md, "Stage and star geometry").

Stage rotation ``R_stage = Rz(W) @ Ry(V) @ Rx(U)`` (active, platform -> lab), mounting
misalignment ``M`` in the same convention, ``v_lab = R_stage @ M @ v_sensor``; the collimated star
is at lab direction (0, 0, 1). Pinhole after He et al. eq. 1 (``x_mm = -f s_x / s_z``), distortion
after He et al. eq. 8 (distorted = ideal + delta(ideal), mm about the principal point), then
``x_px = cx + (x_mm + dx) / pitch_mm`` with pixel centres at integers.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

STAR_LAB = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class DistortionSpec:
    """He et al. eq. 8 coefficients, image coordinates in mm: k1 [mm^-2], k2 [mm^-4], k3 [mm^-6],
    p1, p2 [mm^-1], p3 [mm^-2]."""

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    p3: float = 0.0


@dataclass(frozen=True)
class CameraTruth:
    """True camera model: focal length, pixel pitch, array size, principal point, distortion."""

    focal_mm: float
    pitch_um: float
    width_px: int
    height_px: int
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # from ((W-1)/2, (H-1)/2)
    distortion: DistortionSpec = field(default_factory=DistortionSpec)

    @property
    def pitch_mm(self) -> float:
        return self.pitch_um * 1e-3

    @property
    def principal_point_px(self) -> tuple[float, float]:
        """Absolute principal point (cx, cy) in sensor pixels."""
        return (
            (self.width_px - 1) / 2.0 + self.principal_offset_px[0],
            (self.height_px - 1) / 2.0 + self.principal_offset_px[1],
        )


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_matrix(u_deg: float, v_deg: float, w_deg: float) -> np.ndarray:
    """Active rotation ``Rz(W) @ Ry(V) @ Rx(U)`` (angles in degrees), 3 x 3."""
    return _rz(np.radians(w_deg)) @ _ry(np.radians(v_deg)) @ _rx(np.radians(u_deg))


def star_direction_sensor(
    pose: Mapping[str, float], misalignment_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """Unit vector towards the collimated star in the sensor frame, shape [3].

    `pose` holds stage axes (U, V, W in degrees; missing axes are 0; X, Y, Z do not move the
    image). `misalignment_deg` = (m_u, m_v, m_w) of the sensor on the platform.
    """
    r_stage = rotation_matrix(pose.get("U", 0.0), pose.get("V", 0.0), pose.get("W", 0.0))
    mount = rotation_matrix(*misalignment_deg)
    return (r_stage @ mount).T @ STAR_LAB


def ideal_image_mm(
    direction_sensor: np.ndarray, truth: CameraTruth
) -> tuple[np.ndarray, np.ndarray]:
    """Ideal (undistorted) pinhole image point in mm about the principal point, for [..., 3]
    directions. Directions with ``s_z <= 0`` (behind the sensor) give NaN."""
    d = np.asarray(direction_sensor, dtype=np.float64)
    sz = d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(sz > 0.0, 1.0 / np.where(sz > 0.0, sz, 1.0), np.nan)
    return -truth.focal_mm * d[..., 0] * inv, -truth.focal_mm * d[..., 1] * inv


def distort_mm(
    x_mm: np.ndarray, y_mm: np.ndarray, d: DistortionSpec
) -> tuple[np.ndarray, np.ndarray]:
    """Distorted point (mm about the principal point) = ideal + delta(ideal), He et al. eq. 8."""
    x = np.asarray(x_mm, dtype=np.float64)
    y = np.asarray(y_mm, dtype=np.float64)
    r2 = x * x + y * y
    radial = d.k1 * r2 + d.k2 * r2**2 + d.k3 * r2**3
    decentre = 1.0 + d.p3 * r2
    dx = x * radial + (d.p1 * (r2 + 2.0 * x * x) + 2.0 * d.p2 * x * y) * decentre
    dy = y * radial + (2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * y * y)) * decentre
    return x + dx, y + dy


def project(direction_sensor: np.ndarray, truth: CameraTruth) -> tuple[np.ndarray, np.ndarray]:
    """Sensor pixel position (x_px, y_px) of star directions [..., 3] in the sensor frame
    (pinhole + distortion + principal point). NaN for directions behind the sensor."""
    x_mm, y_mm = ideal_image_mm(direction_sensor, truth)
    xd_mm, yd_mm = distort_mm(x_mm, y_mm, truth.distortion)
    cx, cy = truth.principal_point_px
    return cx + xd_mm / truth.pitch_mm, cy + yd_mm / truth.pitch_mm


def field_position(
    direction_sensor: np.ndarray, truth: CameraTruth
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised field (hx, hy) of directions [..., 3]: the ideal image point about the principal
    point divided by the half-size of the array (mm), so +-1 at the array edges along x and y."""
    x_mm, y_mm = ideal_image_mm(direction_sensor, truth)
    half_w_mm = 0.5 * truth.width_px * truth.pitch_mm
    half_h_mm = 0.5 * truth.height_px * truth.pitch_mm
    return x_mm / half_w_mm, y_mm / half_h_mm


def roi_bounds(roi: object) -> tuple[int, int, int, int]:
    """(col0, row0, width, height) of a tuple or of an object with those attributes (`Roi`)."""
    if hasattr(roi, "col0"):
        vals = (roi.col0, roi.row0, roi.width, roi.height)  # type: ignore[attr-defined]
    else:
        vals = tuple(roi)  # type: ignore[arg-type]
    if len(vals) != 4 or any(int(v) != v for v in vals) or vals[2] < 1 or vals[3] < 1:
        raise ValueError(f"roi must be integers (col0, row0, width, height), size >= 1: {roi!r}")
    return int(vals[0]), int(vals[1]), int(vals[2]), int(vals[3])
