"""Star geometry of the simulated bench (docs/architecture.md, "Stage and star geometry").

Stage rotation ``R_stage = Rz(W) @ Ry(V) @ Rx(U)`` (active, platform -> lab), mounting
misalignment ``M`` in the same convention, ``v_lab = R_stage @ M @ v_sensor``; the collimated star
is at lab direction (0, 0, 1). Pinhole after He et al. eq. 1 (``x_mm = -f s_x / s_z``), distortion
after He et al. eq. 8 (distorted = ideal + delta(ideal), mm about the principal point), then
``x_px = cx + (x_mm + dx) / pitch_mm`` with pixel centres at integers.

Lenses outside that family (`LensSpec`, docs/config.md ``[sim.geometry]``), in this order: the
radial projection ``r(theta)`` replaces ``f tan(theta)`` (equidistant ``f theta``, stereographic
``2 f tan(theta / 2)``, or a blend with the pinhole); eq. 8 with its radial terms centred on a
decentred element's axis; thin prism; the detector plane tilted about the axis point (OpenCV's
tilted model, an exact ray-plane intersection); a displacement map in pixels. The principal point
of `CameraTruth` is the *axis point*: where the optical axis meets the detector. With every
`LensSpec` term at its default the projection is the pinhole + eq. 8 above, bit for bit.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import RectBivariateSpline

from station.errors import ConfigError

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


PROJECTIONS = ("pinhole", "equidistant", "stereographic")
_MAP_KEYS = ("x_px", "y_px", "dx_px", "dy_px")


@dataclass(frozen=True, eq=False)
class DistortionMap:
    """Displacement map in pixels: ``dx_px``, ``dy_px`` [ny, nx] at the nodes ``x_px`` [nx],
    ``y_px`` [ny] (sensor pixels, increasing), interpolated by bicubic splines through the nodes;
    outside the grid the value at the nearest grid edge. `sha256` identifies the file."""

    x_px: np.ndarray
    y_px: np.ndarray
    dx_px: np.ndarray
    dy_px: np.ndarray
    path: str = ""
    sha256: str = ""
    _splines: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        splines = tuple(
            RectBivariateSpline(self.y_px, self.x_px, d, kx=3, ky=3, s=0)
            for d in (self.dx_px, self.dy_px)
        )
        object.__setattr__(self, "_splines", splines)

    def displacement_px(self, x_px: np.ndarray, y_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dx, dy) px at sensor positions (x_px, y_px), any matching shapes; NaN stays NaN."""
        x = np.asarray(x_px, dtype=np.float64)
        y = np.asarray(y_px, dtype=np.float64)
        xc = np.clip(np.nan_to_num(x), self.x_px[0], self.x_px[-1])
        yc = np.clip(np.nan_to_num(y), self.y_px[0], self.y_px[-1])
        bad = np.isnan(x) | np.isnan(y)
        out = [np.where(bad, np.nan, sp.ev(yc, xc)) for sp in self._splines]
        return out[0], out[1]

    def jacobian(self, x_px: float, y_px: float) -> list[list[float]]:
        """[[d dx/dx, d dx/dy], [d dy/dx, d dy/dy]] at one position inside the grid: the map's
        change of local scale and rotation there (1e-4 of scale is 5 um of focal length at
        51.5 mm)."""
        return [
            [float(sp.ev(y_px, x_px, dy=1)), float(sp.ev(y_px, x_px, dx=1))] for sp in self._splines
        ]


def load_distortion_map(path: str | Path, width_px: int, height_px: int) -> DistortionMap:
    """Read a displacement map (.npz with ``x_px``, ``y_px``, ``dx_px``, ``dy_px``) that must
    cover every pixel centre of a `width_px` x `height_px` array; `ConfigError` if it is missing
    or malformed."""
    path = Path(path)
    where = "sim.geometry.distortion_map"
    try:
        raw = path.read_bytes()
        with np.load(path) as data:
            arrays = {k: np.asarray(data[k], dtype=np.float64) for k in data.files}
    except (OSError, ValueError) as error:
        raise ConfigError(
            [f"{where}: cannot read {path}: {error} (give an .npz with x_px, y_px, dx_px, dy_px)"],
            str(path),
        ) from None
    problems = [f"{where}: {path} has no array {k!r}" for k in _MAP_KEYS if k not in arrays]
    if not problems:
        x, y = arrays["x_px"], arrays["y_px"]
        if x.ndim != 1 or y.ndim != 1 or x.size < 4 or y.size < 4:
            problems.append(f"{where}: x_px and y_px must be 1-D with at least 4 nodes each")
        elif not (np.all(np.diff(x) > 0) and np.all(np.diff(y) > 0)):
            problems.append(f"{where}: x_px and y_px must be strictly increasing")
        elif x[0] > 0 or y[0] > 0 or x[-1] < width_px - 1 or y[-1] < height_px - 1:
            problems.append(
                f"{where}: the grid x {x[0]}..{x[-1]}, y {y[0]}..{y[-1]} px must cover the "
                f"pixel centres 0..{width_px - 1}, 0..{height_px - 1}"
            )
        for k in ("dx_px", "dy_px"):
            if arrays[k].shape != (y.size, x.size) or not np.all(np.isfinite(arrays[k])):
                problems.append(f"{where}: {k} must be finite with shape (len(y_px), len(x_px))")
    if problems:
        raise ConfigError(problems, str(path))
    return DistortionMap(
        arrays["x_px"],
        arrays["y_px"],
        arrays["dx_px"],
        arrays["dy_px"],
        path=str(path),
        sha256=hashlib.sha256(raw).hexdigest(),
    )


@dataclass(frozen=True)
class LensSpec:
    """Lens terms beyond the pinhole + eq. 8 (defaults: none of them).

    projection: radial mapping, ``r = (1 - t) f tan(theta) + t r_named(theta)`` with
    t = `projection_blend` (equidistant ``r_named = f theta``, stereographic
    ``2 f tan(theta / 2)``); f is the paraxial focal length in every case.
    thin_prism: OpenCV's (s1, s2, s3, s4) in mm units about the axis point,
    ``dx = s1 r^2 + s2 r^4``, ``dy = s3 r^2 + s4 r^4`` (s1, s3 [mm^-1]; s2, s4 [mm^-3]).
    radial_centre_offset_px: a decentred element: eq. 8's radial terms (k1, k2, k3) are centred
    on its axis, this far from the axis point (to first order p1 = -k1 c_x, p2 = -k1 c_y, mm).
    detector_tilt_deg: (tau_x, tau_y), OpenCV's tilted-sensor angles: the detector plane turned
    about the axis point by ``Rx(tau_x) @ Ry(tau_y)`` in OpenCV's camera frame (our sensor frame
    turned 180 deg about Z: x_cv = -s_x, y_cv = -s_y).
    distortion_map: a displacement added last, in pixels at the position reached so far.
    """

    projection: str = "pinhole"
    projection_blend: float = 1.0
    thin_prism: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    radial_centre_offset_px: tuple[float, float] = (0.0, 0.0)
    detector_tilt_deg: tuple[float, float] = (0.0, 0.0)
    distortion_map: DistortionMap | None = None

    def __post_init__(self) -> None:
        if self.projection not in PROJECTIONS:
            raise ValueError(f"projection must be one of {PROJECTIONS}, got {self.projection!r}")
        if not 0.0 <= self.projection_blend <= 1.0:
            raise ValueError(f"projection_blend must be in [0, 1], got {self.projection_blend}")

    @property
    def tilt_matrix(self) -> np.ndarray:
        """OpenCV's ``R(tau_x, tau_y) = RotY(tau_y) @ RotX(tau_x)``: rows are the detector's
        axes (e1 along columns, e2 along rows, normal n) in OpenCV's camera frame."""
        tx, ty = np.radians(self.detector_tilt_deg)
        rot_x = np.array(
            [[1.0, 0.0, 0.0], [0.0, np.cos(tx), np.sin(tx)], [0.0, -np.sin(tx), np.cos(tx)]]
        )
        rot_y = np.array(
            [[np.cos(ty), 0.0, -np.sin(ty)], [0.0, 1.0, 0.0], [np.sin(ty), 0.0, np.cos(ty)]]
        )
        return rot_y @ rot_x


def lens_spec(geometry, width_px: int, height_px: int) -> LensSpec:
    """`LensSpec` of a config's ``[sim.geometry]`` section (absent keys: the defaults)."""
    prism = geometry.thin_prism
    return LensSpec(
        projection=geometry.projection or "pinhole",
        projection_blend=1.0 if geometry.projection_blend is None else geometry.projection_blend,
        thin_prism=(0.0,) * 4 if prism is None else (prism.s1, prism.s2, prism.s3, prism.s4),
        radial_centre_offset_px=tuple(geometry.radial_centre_offset_px or (0.0, 0.0)),
        detector_tilt_deg=tuple(geometry.detector_tilt_deg or (0.0, 0.0)),
        distortion_map=None
        if geometry.distortion_map is None
        else load_distortion_map(geometry.distortion_map, width_px, height_px),
    )


@dataclass(frozen=True)
class CameraTruth:
    """True camera model: focal length, pixel pitch, array size, principal point (the axis
    point), eq. 8 distortion and the terms beyond them (`LensSpec`)."""

    focal_mm: float
    pitch_um: float
    width_px: int
    height_px: int
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # from ((W-1)/2, (H-1)/2)
    distortion: DistortionSpec = field(default_factory=DistortionSpec)
    lens: LensSpec = field(default_factory=LensSpec)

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


def lens_image_mm(
    direction_sensor: np.ndarray, truth: CameraTruth
) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted image point in mm about the axis point under the lens's radial projection
    (`LensSpec.projection`), for [..., 3] directions; NaN behind the sensor."""
    x_mm, y_mm = ideal_image_mm(direction_sensor, truth)
    lens = truth.lens
    if lens.projection == "pinhole" or lens.projection_blend == 0.0:
        return x_mm, y_mm
    d = np.asarray(direction_sensor, dtype=np.float64)
    rho = np.hypot(d[..., 0], d[..., 1])
    theta = np.arctan2(rho, d[..., 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        named = theta if lens.projection == "equidistant" else 2.0 * np.tan(theta / 2.0)
        ratio = np.where(rho > 0.0, named / np.tan(theta), 1.0)  # r_named / (f tan theta)
    scale = (1.0 - lens.projection_blend) + lens.projection_blend * ratio
    return x_mm * scale, y_mm * scale


def distort_mm(
    x_mm: np.ndarray,
    y_mm: np.ndarray,
    d: DistortionSpec,
    radial_centre_mm: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Distorted point (mm about the principal point) = ideal + delta(ideal), He et al. eq. 8;
    the radial terms are centred on `radial_centre_mm` (a decentred element's axis)."""
    x = np.asarray(x_mm, dtype=np.float64)
    y = np.asarray(y_mm, dtype=np.float64)
    r2 = x * x + y * y
    xc = x - radial_centre_mm[0]
    yc = y - radial_centre_mm[1]
    rc2 = xc * xc + yc * yc
    radial = d.k1 * rc2 + d.k2 * rc2**2 + d.k3 * rc2**3
    decentre = 1.0 + d.p3 * r2
    dx = xc * radial + (d.p1 * (r2 + 2.0 * x * x) + 2.0 * d.p2 * x * y) * decentre
    dy = yc * radial + (2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * y * y)) * decentre
    return x + dx, y + dy


def thin_prism_mm(
    x_mm: np.ndarray, y_mm: np.ndarray, s: tuple[float, float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Point plus OpenCV's thin-prism displacement (mm about the axis point):
    ``dx = s1 r^2 + s2 r^4``, ``dy = s3 r^2 + s4 r^4``."""
    r2 = x_mm * x_mm + y_mm * y_mm
    return x_mm + s[0] * r2 + s[1] * r2**2, y_mm + s[2] * r2 + s[3] * r2**2


def tilt_mm(
    x_mm: np.ndarray, y_mm: np.ndarray, focal_mm: float, lens: LensSpec
) -> tuple[np.ndarray, np.ndarray]:
    """Point of the untilted image plane (mm about the axis point, at distance f from the
    projection centre) moved to where its ray meets the tilted detector, in the detector's own
    coordinates about the axis point (OpenCV's tilt homography)."""
    r = lens.tilt_matrix
    a = np.asarray(x_mm, dtype=np.float64) / focal_mm
    b = np.asarray(y_mm, dtype=np.float64) / focal_mm
    q0 = r[0, 0] * a + r[0, 1] * b + r[0, 2]
    q1 = r[1, 0] * a + r[1, 1] * b + r[1, 2]
    q2 = r[2, 0] * a + r[2, 1] * b + r[2, 2]
    return (
        focal_mm * (r[2, 2] * q0 - r[0, 2] * q2) / q2,
        focal_mm * (r[2, 2] * q1 - r[1, 2] * q2) / q2,
    )


def project(direction_sensor: np.ndarray, truth: CameraTruth) -> tuple[np.ndarray, np.ndarray]:
    """Sensor pixel position (x_px, y_px) of star directions [..., 3] in the sensor frame
    (projection, distortion, tilt, principal point, map). NaN for directions behind the sensor."""
    lens = truth.lens
    x_mm, y_mm = lens_image_mm(direction_sensor, truth)
    centre_mm = tuple(c * truth.pitch_mm for c in lens.radial_centre_offset_px)
    xd_mm, yd_mm = distort_mm(x_mm, y_mm, truth.distortion, centre_mm)
    if any(lens.thin_prism):
        xd_mm, yd_mm = thin_prism_mm(xd_mm, yd_mm, lens.thin_prism)
    if any(lens.detector_tilt_deg):
        xd_mm, yd_mm = tilt_mm(xd_mm, yd_mm, truth.focal_mm, lens)
    cx, cy = truth.principal_point_px
    x_px, y_px = cx + xd_mm / truth.pitch_mm, cy + yd_mm / truth.pitch_mm
    if lens.distortion_map is not None:
        dx_px, dy_px = lens.distortion_map.displacement_px(x_px, y_px)
        x_px, y_px = x_px + dx_px, y_px + dy_px
    return x_px, y_px


def ring_images_px(
    truth: CameraTruth, focal_mm: float, radii_px: np.ndarray, n_per_ring: int
) -> list[np.ndarray]:
    """Star images [n_per_ring, 2] px of concentric rings of directions about the boresight (He
    et al. 2011's principal-point target): ring k's directions point at the ideal image points
    at `radii_px[k]` (px of `truth`'s pitch) from the axis for a lens of `focal_mm`, at
    `n_per_ring` equal angles from 0; imaged through `truth` (`project`)."""
    phi = np.linspace(0.0, 2 * np.pi, n_per_ring, endpoint=False)
    rings = []
    for radius_px in radii_px:
        ideal_mm = radius_px * truth.pitch_mm * np.column_stack([np.cos(phi), np.sin(phi)])
        s = np.column_stack([-ideal_mm, np.full(len(phi), focal_mm)])
        rings.append(np.column_stack(project(s / np.linalg.norm(s, axis=1, keepdims=True), truth)))
    return rings


def field_position(
    direction_sensor: np.ndarray, truth: CameraTruth
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised field (hx, hy) of directions [..., 3]: the ideal image point about the principal
    point divided by the half-size of the array (mm), so +-1 at the array edges along x and y."""
    x_mm, y_mm = ideal_image_mm(direction_sensor, truth)
    half_w_mm = 0.5 * truth.width_px * truth.pitch_mm
    half_h_mm = 0.5 * truth.height_px * truth.pitch_mm
    return x_mm / half_w_mm, y_mm / half_h_mm


def rotation_angles_deg(matrix: np.ndarray) -> tuple[float, float, float]:
    """(u, v, w) deg with ``rotation_matrix(u, v, w) == matrix`` (|v| < 90 deg)."""
    m = np.asarray(matrix, dtype=np.float64)
    u = np.arctan2(m[2, 1], m[2, 2])
    v = -np.arcsin(np.clip(m[2, 0], -1.0, 1.0))
    w = np.arctan2(m[1, 0], m[0, 0])
    return float(np.degrees(u)), float(np.degrees(v)), float(np.degrees(w))


def lens_truth(truth: CameraTruth, misalignment_deg: tuple[float, float, float]) -> dict:
    """Truth of the lens beyond eq. 8, for scoring (docs/results.md, "Truth of a non-Brown lens").

    ``axis_point_px``: where the optical axis meets the detector (the simulator's principal
    point). ``perpendicular_foot_px`` and ``perpendicular_distance_mm``: foot of the perpendicular
    from the projection centre onto the (tilted) detector and its length. ``pinhole_equivalent``:
    the untilted pinhole camera that images every direction exactly as the tilted detector does
    when no distortion acts (principal point at the foot, focal length the perpendicular distance,
    misalignment turned by the tilt). ``platform_axis_image_px``: image of the platform's +Z axis
    (stage at zero), which the roll circles are centred on; gauge-free. ``platform_direction_grid``:
    25 unit vectors in the platform frame and the true pixel of each: the pixel -> platform
    direction map, which every gauge shares.
    """
    lens = truth.lens
    r = lens.tilt_matrix
    cx, cy = truth.principal_point_px
    foot_px = (
        cx - truth.focal_mm * r[0, 2] / truth.pitch_mm,
        cy - truth.focal_mm * r[1, 2] / truth.pitch_mm,
    )
    mount = rotation_matrix(*misalignment_deg)
    flip = np.diag([-1.0, -1.0, 1.0])  # sensor frame <-> OpenCV's camera frame
    equivalent_mount = mount @ flip @ r.T @ flip
    px, py = project(mount.T @ STAR_LAB, truth)
    # gauge-free check of a direction map: platform-frame directions over 90 % of the half
    # field (5 x 5, imaged about the array centre by the nominal pinhole) and their true pixels
    half_mm = 0.9 * 0.5 * truth.pitch_mm * np.array([truth.width_px, truth.height_px])
    gx, gy = np.meshgrid(np.linspace(-1, 1, 5) * half_mm[0], np.linspace(-1, 1, 5) * half_mm[1])
    platform = np.stack([-gx.ravel(), -gy.ravel(), np.full(gx.size, truth.focal_mm)], axis=-1)
    platform /= np.linalg.norm(platform, axis=-1, keepdims=True)
    grid_x, grid_y = project(platform @ mount, truth)  # rows: M.T @ d
    dmap = lens.distortion_map
    return {
        "projection": lens.projection,
        "projection_blend": lens.projection_blend,
        "thin_prism": list(lens.thin_prism),
        "radial_centre_offset_px": list(lens.radial_centre_offset_px),
        "detector_tilt_deg": list(lens.detector_tilt_deg),
        "distortion_map": None
        if dmap is None
        else {
            "path": dmap.path,
            "sha256": dmap.sha256,
            "displacement_at_axis_px": [float(v) for v in dmap.displacement_px(cx, cy)],
            "jacobian_at_axis": dmap.jacobian(cx, cy),
        },
        "axis_point_px": [cx, cy],
        "perpendicular_foot_px": [float(foot_px[0]), float(foot_px[1])],
        "perpendicular_distance_mm": float(truth.focal_mm * r[2, 2]),
        "pinhole_equivalent": {
            "principal_point_px": [float(foot_px[0]), float(foot_px[1])],
            "focal_mm": float(truth.focal_mm * r[2, 2]),
            "mounting_misalignment_deg": list(rotation_angles_deg(equivalent_mount)),
        },
        "platform_axis_image_px": [float(px), float(py)],
        "platform_direction_grid": {
            "directions": platform.tolist(),
            "pixels_px": np.stack([grid_x, grid_y], axis=-1).tolist(),
        },
        "compare_with": {
            "focal_mm": "focal_mm",
            "principal_point_px": "axis_point_px, with mounting_misalignment_deg; tilted "
            "detector: pinhole_equivalent (the data cannot tell the two gauges apart)",
            "misalignment_deg": "mounting_misalignment_deg (axis-point gauge) or "
            "pinhole_equivalent.mounting_misalignment_deg (foot gauge)",
            "roll_centre_px": "platform_axis_image_px",
            "direction_map": "platform_direction_grid (the fitted map with its misalignment)",
        },
    }


def roi_bounds(roi: object) -> tuple[int, int, int, int]:
    """(col0, row0, width, height) of a tuple or of an object with those attributes (`Roi`)."""
    if hasattr(roi, "col0"):
        vals = (roi.col0, roi.row0, roi.width, roi.height)  # type: ignore[attr-defined]
    else:
        vals = tuple(roi)  # type: ignore[arg-type]
    if len(vals) != 4 or any(int(v) != v for v in vals) or vals[2] < 1 or vals[3] < 1:
        raise ValueError(f"roi must be integers (col0, row0, width, height), size >= 1: {roi!r}")
    return int(vals[0]), int(vals[1]), int(vals[2]), int(vals[3])
