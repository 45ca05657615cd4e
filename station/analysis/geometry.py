"""Stage kinematics and projection conventions of the station (docs/architecture.md).

- Rotations are active and right-handed; stage pose angles ``(U, V, W)`` in degrees about the lab
  X, Y, Z axes: ``R_stage = Rz(W) @ Ry(V) @ Rx(U)`` (platform -> lab). The mounting misalignment
  ``M = Rz(m_w) @ Ry(m_v) @ Rx(m_u)`` maps sensor -> platform:
  ``v_lab = R_stage @ M @ v_sensor``.
- The collimated star is at lab direction ``(0, 0, 1)``; in the sensor frame
  ``s = (R_stage @ M).T @ (0, 0, 1)``. Translations do not move the image.
- He et al. eq. 1: ``w = [-(x - cx), -(y - cy), f] / norm``, so the ideal image point in mm about
  the principal point is ``x_mm = -f s_x / s_z``, ``y_mm = -f s_y / s_z``.
- Arrays of vectors are ``[n, 3]``; image points are ``[n, 2]`` as ``(x, y)``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from station.errors import AnalysisError

STAR_LAB = np.array([0.0, 0.0, 1.0])


def rot_x(angle_deg: float) -> np.ndarray:
    """Active rotation about X by `angle_deg`, 3 x 3.

    Parameters
    ----------
    angle_deg : float
        Rotation angle (deg), right-handed about +X.

    Returns
    -------
    array [3, 3]
        The rotation matrix (applied as ``R @ v``).
    """
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_deg: float) -> np.ndarray:
    """Active rotation about Y by `angle_deg`, 3 x 3.

    Parameters
    ----------
    angle_deg : float
        Angle in degrees; a positive angle turns +Z towards +X.

    Returns
    -------
    array [3, 3]
        ``R`` with ``R @ (0, 0, 1) = (sin a, 0, cos a)``.
    """
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_deg: float) -> np.ndarray:
    """Active rotation about Z by `angle_deg`, 3 x 3.

    Parameters
    ----------
    angle_deg : float
        Angle (deg) about the boresight axis: +X turns towards +Y (the stage's W).

    Returns
    -------
    array [3, 3]
        Matrix applied to column vectors; its transpose undoes it.
    """
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_uvw(u_deg: float, v_deg: float, w_deg: float) -> np.ndarray:
    """``Rz(w) @ Ry(v) @ Rx(u)``: the stage rotation and the misalignment convention, 3 x 3.

    Parameters
    ----------
    u_deg, v_deg, w_deg : float
        Angles about the X, Y and Z axes (deg).

    Returns
    -------
    array [3, 3]
        The rotation (platform -> lab for a stage pose, sensor -> platform for a misalignment).
    """
    return rot_z(w_deg) @ rot_y(v_deg) @ rot_x(u_deg)


def uvw_from_rotation(rotation: np.ndarray) -> tuple[float, float, float]:
    """Angles ``(u, v, w)`` in degrees with ``rotation_uvw(u, v, w) == rotation`` (|v| < 90 deg).

    Parameters
    ----------
    rotation : array [3, 3]
        A rotation matrix.

    Returns
    -------
    (float, float, float)
        ``(u_deg, v_deg, w_deg)``; u and w in (-180, 180], v in [-90, 90] deg.
    """
    r = np.asarray(rotation, dtype=float)
    v = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    u = np.arctan2(r[2, 1], r[2, 2])
    w = np.arctan2(r[1, 0], r[0, 0])
    return float(np.degrees(u)), float(np.degrees(v)), float(np.degrees(w))


def _pose_angles(poses: Iterable[Mapping[str, float]] | np.ndarray) -> np.ndarray:
    """Poses as dicts (axes U, V, W; missing = 0) or an array [n, 3] of (U, V, W) deg -> [n, 3]."""
    if isinstance(poses, np.ndarray):
        angles = np.atleast_2d(np.asarray(poses, dtype=float))
    else:
        angles = np.array([[p.get("U", 0.0), p.get("V", 0.0), p.get("W", 0.0)] for p in poses])
    if angles.ndim != 2 or angles.shape[1] != 3:
        raise AnalysisError(
            f"poses must be dicts with U, V, W or an array [n, 3] of (U, V, W) deg; "
            f"got shape {angles.shape}. Pass one (U, V, W) triple per control point."
        )
    return angles


def star_directions_sensor(
    poses: Iterable[Mapping[str, float]] | np.ndarray,
    misalignment_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Unit vectors [n, 3] towards the collimated star in the sensor frame, one per stage pose.

    With the default zero misalignment this gives the *nominal* directions used by the fits.

    Parameters
    ----------
    poses : iterable of mapping or array [n, 3]
        Stage poses: dicts with ``U``, ``V``, ``W`` (deg), or rows ``(U, V, W)`` in deg.
    misalignment_deg : (float, float, float)
        Mounting misalignment ``(m_u, m_v, m_w)`` (deg), sensor -> platform.

    Returns
    -------
    array [n, 3]
        Unit star directions ``(R_stage @ M).T @ (0, 0, 1)`` in the sensor frame.
    """
    mount = rotation_uvw(*misalignment_deg)
    rows = [(rotation_uvw(*a) @ mount).T @ STAR_LAB for a in _pose_angles(poses)]
    return np.array(rows).reshape(-1, 3)


def apply_misalignment(
    directions_nominal: np.ndarray, misalignment_deg: tuple[float, float, float]
) -> np.ndarray:
    """Sensor-frame directions ``M.T @ s_nominal`` [n, 3] from nominal (M = I) directions [n, 3].

    Parameters
    ----------
    directions_nominal : array [n, 3]
        Directions computed with M = I (unit vectors).
    misalignment_deg : (float, float, float)
        Mounting misalignment ``(m_u, m_v, m_w)`` (deg).

    Returns
    -------
    array [n, 3]
        The directions in the misaligned sensor frame (still unit vectors).
    """
    return np.asarray(directions_nominal, dtype=float) @ rotation_uvw(*misalignment_deg)


def pose_for_direction(direction_sensor: np.ndarray) -> np.ndarray:
    """Stage angles [n, 3] ``(U, V, 0)`` deg that put the star at nominal sensor directions [n, 3].

    With ``W = 0``: ``s = (-sin V, sin U cos V, cos U cos V)``, so ``V = -asin(s_x)``,
    ``U = atan2(s_y, s_z)``.

    Parameters
    ----------
    direction_sensor : array [n, 3] or [3]
        Wanted star directions in the sensor frame (M = I); normalised here.

    Returns
    -------
    array [n, 3]
        Stage angles ``(U, V, W = 0)`` in deg, one row per direction.
    """
    s = np.atleast_2d(np.asarray(direction_sensor, dtype=float))
    s = s / np.linalg.norm(s, axis=1, keepdims=True)
    v = -np.arcsin(np.clip(s[:, 0], -1.0, 1.0))
    u = np.arctan2(s[:, 1], s[:, 2])
    return np.column_stack([np.degrees(u), np.degrees(v), np.zeros(len(s))])


def body_roll_pose(u_deg: float, v_deg: float, roll_deg: float) -> tuple[float, float, float]:
    """Stage angles (U, V, W) deg for a tilt (u, v) followed by a roll about the platform's own Z.

    ``R_stage = rotation_uvw(u, v, 0) @ rot_z(roll)``. A plain change of W does not move the image
    (the lab Z axis is the star direction), so the image-plane rotation method needs this roll about
    the platform axis: the star then traces a circle about the image of the platform Z axis.

    Parameters
    ----------
    u_deg, v_deg : float
        The tilt (deg) about X and Y.
    roll_deg : float
        The roll about the platform's Z axis (deg).

    Returns
    -------
    (float, float, float)
        Stage angles ``(U, V, W)`` in deg (`uvw_from_rotation`).
    """
    return uvw_from_rotation(rotation_uvw(u_deg, v_deg, 0.0) @ rot_z(roll_deg))


def direction_to_ideal_mm(directions_sensor: np.ndarray, focal_mm: float) -> np.ndarray:
    """Ideal pinhole image points [n, 2] in mm about the principal point (eq. 1 sign).

    Parameters
    ----------
    directions_sensor : array [n, 3]
        Directions in the sensor frame (any length; ``s_z > 0``).
    focal_mm : float
        Focal length (mm).

    Returns
    -------
    array [n, 2]
        ``(-f s_x / s_z, -f s_y / s_z)`` in mm.

    Raises
    ------
    AnalysisError
        A direction points behind the sensor (``s_z <= 0``).
    """
    s = np.atleast_2d(np.asarray(directions_sensor, dtype=float))
    if np.any(s[:, 2] <= 0.0):
        raise AnalysisError(
            "a direction points behind the sensor (s_z <= 0); check the poses or the frame."
        )
    return -focal_mm * s[:, :2] / s[:, 2:3]


def ideal_mm_to_direction(points_mm: np.ndarray, focal_mm: float) -> np.ndarray:
    """Unit vectors [n, 3] ``[-x, -y, f] / norm`` (He et al. eq. 1) of points [n, 2] in mm.

    Parameters
    ----------
    points_mm : array [n, 2]
        Ideal image points (mm) about the principal point.
    focal_mm : float
        Focal length (mm).

    Returns
    -------
    array [n, 3]
        Unit directions in the sensor frame.
    """
    p = np.atleast_2d(np.asarray(points_mm, dtype=float))
    w = np.column_stack([-p[:, 0], -p[:, 1], np.full(len(p), float(focal_mm))])
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def array_centre_px(width_px: int, height_px: int) -> np.ndarray:
    """Array centre ``((W - 1) / 2, (H - 1) / 2)`` in pixels (pixel centres at integers).

    Parameters
    ----------
    width_px, height_px : int
        Size of the pixel array (px).

    Returns
    -------
    array [2]
        The centre ``(x, y)`` in px.
    """
    return np.array([(width_px - 1) / 2.0, (height_px - 1) / 2.0])


def pixels_to_mm(pixels: np.ndarray, principal_point_px: np.ndarray, pitch_um: float) -> np.ndarray:
    """Image points [n, 2] in mm about the principal point from pixels [n, 2].

    Parameters
    ----------
    pixels : array [n, 2]
        Points ``(x, y)`` in px (pixel centres at integers).
    principal_point_px : array [2]
        Principal point ``(cx, cy)`` in px.
    pitch_um : float
        Pixel pitch (um).

    Returns
    -------
    array [n, 2]
        ``(pixels - principal_point_px) * pitch`` in mm (same axes, no sign flip).
    """
    return (np.atleast_2d(np.asarray(pixels, dtype=float)) - principal_point_px) * pitch_um * 1e-3


def mm_to_pixels(
    points_mm: np.ndarray, principal_point_px: np.ndarray, pitch_um: float
) -> np.ndarray:
    """Pixels [n, 2] of image points [n, 2] in mm about the principal point.

    Parameters
    ----------
    points_mm : array [n, 2]
        Image points (mm) about the principal point.
    principal_point_px, pitch_um : array [2], float
        As `pixels_to_mm` takes them (px, um).

    Returns
    -------
    array [n, 2]
        Points ``(x, y)`` in px (inverse of `pixels_to_mm`).
    """
    return np.asarray(principal_point_px) + np.atleast_2d(points_mm) / (pitch_um * 1e-3)


def to_opencv_frame(directions_sensor: np.ndarray) -> np.ndarray:
    """Directions [n, 3] in OpenCV's camera frame: ``(-s_x, -s_y, s_z)``.

    OpenCV projects ``u = cx + fx X / Z``; the station's eq. 1 has ``x = cx - f s_x / s_z``, so the
    two frames differ by a half turn about the boresight.

    Parameters
    ----------
    directions_sensor : array [n, 3]
        Directions in the station's sensor frame.

    Returns
    -------
    array [n, 3]
        The same directions in OpenCV's camera frame.
    """
    return np.asarray(directions_sensor, dtype=float) * np.array([-1.0, -1.0, 1.0])


def roll_axis_image_offset_px(
    misalignment_deg: tuple[float, float, float], focal_mm: float, pitch_um: float
) -> np.ndarray:
    """Offset (x, y) px of the image of the platform Z axis from the principal point.

    The roll axis in the sensor frame is ``M.T @ (0, 0, 1) = (-sin m_v, cos m_v sin m_u,
    cos m_v cos m_u)``, whose pinhole image is ``(f tan m_v / cos m_u, -f tan m_u)`` mm: about
    f times the misalignment (0.05 deg at f = 51.5 mm is 45 um, 6.8 px at 6.59 um).

    Parameters
    ----------
    misalignment_deg : (float, float, float)
        Mounting misalignment ``(m_u, m_v, m_w)`` (deg); m_w does not enter.
    focal_mm : float
        Focal length (mm).
    pitch_um : float
        Pixel pitch (um).

    Returns
    -------
    array [2]
        The offset ``(dx, dy)`` in px.
    """
    mu, mv = np.radians(misalignment_deg[0]), np.radians(misalignment_deg[1])
    return np.array([focal_mm * np.tan(mv) / np.cos(mu), -focal_mm * np.tan(mu)]) / (
        pitch_um * 1e-3
    )
