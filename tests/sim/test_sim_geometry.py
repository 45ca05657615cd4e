"""Geometry against He et al. 2011 settings (SEEDS.md section B), with an independent eq. 8."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim_backend.geometry import (
    CameraTruth,
    DistortionSpec,
    distort_mm,
    field_position,
    project,
    rotation_matrix,
    star_direction_sensor,
)
from tests.shipped import HE_DISTORTION, HE_FOCAL_MM, HE_HEIGHT_PX, HE_MISALIGNMENT_DEG, HE_WIDTH_PX

FOCAL_MM, WIDTH_PX, HEIGHT_PX = HE_FOCAL_MM, HE_WIDTH_PX, HE_HEIGHT_PX  # the He sensor
PITCH_UM = 2 * FOCAL_MM * np.tan(np.radians(8.5)) / WIDTH_PX * 1e3  # the paper's 17 deg field
COEFFS = dict(HE_DISTORTION)
MISALIGNMENT_DEG = HE_MISALIGNMENT_DEG


@pytest.fixture(scope="module")
def he_truth() -> CameraTruth:
    return CameraTruth(
        FOCAL_MM, PITCH_UM, WIDTH_PX, HEIGHT_PX, (3.5, 2.0), DistortionSpec(**COEFFS)
    )


def eq8_pixel(direction: np.ndarray) -> tuple[float, float]:
    """Independent projection: pinhole (He eq. 1 inverted), eq. 8 as printed, principal point."""
    k1, k2, k3, p1, p2, p3 = (COEFFS[k] for k in ("k1", "k2", "k3", "p1", "p2", "p3"))
    x = -FOCAL_MM * direction[0] / direction[2]
    y = -FOCAL_MM * direction[1] / direction[2]
    r2 = x**2 + y**2
    dx = x * (k1 * r2 + k2 * r2**2 + k3 * r2**3) + (p1 * (r2 + 2 * x**2) + 2 * p2 * x * y) * (
        1 + p3 * r2
    )
    dy = y * (k1 * r2 + k2 * r2**2 + k3 * r2**3) + (2 * p1 * x * y + p2 * (r2 + 2 * y**2)) * (
        1 + p3 * r2
    )
    pitch_mm = PITCH_UM / 1000
    return (WIDTH_PX - 1) / 2 + 3.5 + (x + dx) / pitch_mm, (HEIGHT_PX - 1) / 2 + 2.0 + (
        y + dy
    ) / pitch_mm


def test_pitch_is_6_59_um():
    assert PITCH_UM == pytest.approx(6.59, abs=0.005)


def test_principal_point_is_an_offset_from_the_array_centre(he_truth):
    assert he_truth.principal_point_px == (1167.5 + 3.5, 1167.5 + 2.0)


def test_corner_distortion_exceeds_2_px(he_truth):
    cx, cy = he_truth.principal_point_px
    pitch_mm = PITCH_UM / 1000
    for col, row in [(0, 0), (WIDTH_PX - 1, 0), (0, HEIGHT_PX - 1), (WIDTH_PX - 1, HEIGHT_PX - 1)]:
        x_mm, y_mm = (col - cx) * pitch_mm, (row - cy) * pitch_mm
        xd, yd = distort_mm(x_mm, y_mm, he_truth.distortion)
        shift_px = np.hypot(xd - x_mm, yd - y_mm) / pitch_mm
        print(f"corner ({col}, {row}): distortion {shift_px:.2f} px")
        assert 2.0 < shift_px < 8.0


def test_rotation_convention_matches_extrinsic_xyz():
    for angles in [(10.0, 0, 0), (0, -7.0, 0), (0, 0, 33.0), (3.0, -4.0, 25.0)]:
        expected = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()  # Rz Ry Rx
        assert np.allclose(rotation_matrix(*angles), expected, atol=1e-15)


def test_projection_matches_independent_eq8(he_truth):
    mount = Rotation.from_euler("xyz", MISALIGNMENT_DEG, degrees=True)
    rng = np.random.default_rng(11)
    poses = [{"U": 0.0, "V": 0.0, "W": 0.0}, {"U": 8.0, "V": -8.0, "W": 1.0, "X": 3.0}]
    poses += [
        {"U": u, "V": v, "W": w}
        for u, v, w in zip(rng.uniform(-8, 8, 40), rng.uniform(-8, 8, 40), rng.uniform(-5, 5, 40))
    ]
    for pose in poses:
        stage = Rotation.from_euler("xyz", [pose["U"], pose["V"], pose["W"]], degrees=True)
        s = (stage * mount).inv().apply([0.0, 0.0, 1.0])
        direction = star_direction_sensor(pose, MISALIGNMENT_DEG)
        assert np.allclose(direction, s, atol=1e-14)
        x_px, y_px = project(direction, he_truth)
        x_ref, y_ref = eq8_pixel(s)
        assert abs(x_px - x_ref) < 1e-8 and abs(y_px - y_ref) < 1e-8


def test_projection_is_vectorised(he_truth):
    dirs = np.stack([star_direction_sensor({"U": u, "V": -u}) for u in np.linspace(-5, 5, 7)])
    x_px, y_px = project(dirs.reshape(7, 1, 3), he_truth)
    assert x_px.shape == (7, 1)
    for i, d in enumerate(dirs):
        assert project(d, he_truth)[0] == pytest.approx(x_px[i, 0], abs=1e-12)


def test_tilt_about_y_moves_the_star_along_plus_x_by_f_tan():
    truth = CameraTruth(FOCAL_MM, PITCH_UM, WIDTH_PX, HEIGHT_PX)
    x_px, y_px = project(star_direction_sensor({"V": 5.0}), truth)
    cx, cy = truth.principal_point_px
    assert x_px - cx == pytest.approx(FOCAL_MM * np.tan(np.radians(5.0)) / (PITCH_UM / 1000))
    assert y_px == pytest.approx(cy, abs=1e-9)


def test_translation_does_not_move_the_image(he_truth):
    a = project(star_direction_sensor({"U": 2.0, "V": 1.0}, MISALIGNMENT_DEG), he_truth)
    b = project(
        star_direction_sensor({"U": 2.0, "V": 1.0, "X": 5, "Y": -3, "Z": 1}, MISALIGNMENT_DEG),
        he_truth,
    )
    assert a == b


def test_star_behind_the_sensor_is_nan(he_truth):
    x_px, y_px = project(np.array([0.0, 0.1, -1.0]), he_truth)
    assert np.isnan(x_px) and np.isnan(y_px)


def test_field_position_is_one_at_the_array_edge(he_truth):
    half_fov = np.radians(8.5)
    hx, hy = field_position(np.array([-np.tan(half_fov), 0.0, 1.0]), he_truth)
    assert hx == pytest.approx(1.0, rel=1e-12) and hy == 0.0
