"""Camera models, distortion fields and the station's geometry conventions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from station.analysis import geometry
from station.analysis.camera_fit import fit_camera_model
from station.analysis.camera_models import SensorGeometry
from station.analysis.distortion_models import (
    BrownDistortion,
    PolynomialDistortion,
    ZernikeDistortion,
)
from station.errors import AnalysisError

F_MM, PITCH_UM, N_PX = 51.5, 6.59, 2336
BROWN = np.array([2.0e-5, 2.9e-9, 1.0e-14, -1.2e-5, -1.0e-5, -1.0e-3])
MIS = (0.05, -0.03, 0.2)
SENSOR = SensorGeometry(PITCH_UM, N_PX, N_PX, 51.0)


def _forward(s_true, pp, dist=BROWN):
    """Independent forward model: eq. 1 pinhole, eq. 8 written out, pixel."""
    x, y = -F_MM * s_true[:, 0] / s_true[:, 2], -F_MM * s_true[:, 1] / s_true[:, 2]
    k1, k2, k3, p1, p2, p3 = dist
    r2 = x * x + y * y
    rad = k1 * r2 + k2 * r2**2 + k3 * r2**3
    dx = x * rad + (p1 * (r2 + 2 * x * x) + 2 * p2 * x * y) * (1 + p3 * r2)
    dy = y * rad + (2 * p1 * x * y + p2 * (r2 + 2 * y * y)) * (1 + p3 * r2)
    return np.column_stack(
        [pp[0] + (x + dx) / (PITCH_UM * 1e-3), pp[1] + (y + dy) / (PITCH_UM * 1e-3)]
    )


def _directions(n_side=21, half_deg=8.0):
    a = np.radians(np.linspace(-half_deg, half_deg, n_side))
    tx, ty = np.meshgrid(np.tan(a), np.tan(a))
    s = np.column_stack([tx.ravel(), ty.ravel(), np.ones(tx.size)])
    return s / np.linalg.norm(s, axis=1, keepdims=True)


PP = np.array([(N_PX - 1) / 2 + 3.5, (N_PX - 1) / 2 + 2.0])


@pytest.fixture(scope="module")
def brown_data():
    s_true = _directions()
    s_nom = s_true @ geometry.rotation_uvw(*MIS).T
    return s_true, s_nom, _forward(s_true, PP)


def test_stage_rotation_order_and_star_direction():
    r = geometry.rotation_uvw(10.0, 20.0, 30.0)
    assert np.allclose(r, geometry.rot_z(30) @ geometry.rot_y(20) @ geometry.rot_x(10))
    assert np.allclose(geometry.rot_x(90) @ [0, 1, 0], [0, 0, 1])
    s = geometry.star_directions_sensor([{"U": 3.0, "V": -2.0}])[0]
    u, v = np.radians(3.0), np.radians(-2.0)
    assert np.allclose(s, [-np.sin(v), np.sin(u) * np.cos(v), np.cos(u) * np.cos(v)])
    # a plain W move leaves the star where it is (lab Z is the star direction)
    s_w = geometry.star_directions_sensor([{"U": 3.0, "V": -2.0, "W": 40.0}])[0]
    assert np.allclose(s, s_w)
    assert np.allclose(geometry.pose_for_direction(s[None])[0], [3.0, -2.0, 0.0])


def test_misalignment_and_body_roll():
    poses = np.array([[1.0, -2.0, 5.0], [0.3, 0.1, -7.0]])
    direct = geometry.star_directions_sensor(poses, MIS)
    nominal = geometry.star_directions_sensor(poses)
    assert np.allclose(geometry.apply_misalignment(nominal, MIS), direct)
    u, v, w = geometry.body_roll_pose(2.0, 1.0, 35.0)
    expected = geometry.rotation_uvw(2.0, 1.0, 0.0) @ geometry.rot_z(35.0)
    assert np.allclose(geometry.rotation_uvw(u, v, w), expected)
    axis = geometry.rotation_uvw(*MIS).T @ [0, 0, 1]
    img = -F_MM * axis[:2] / axis[2] / (PITCH_UM * 1e-3)
    assert np.allclose(geometry.roll_axis_image_offset_px(MIS, F_MM, PITCH_UM), img)


def test_ideal_mm_round_trip_and_eq1_sign():
    s = _directions(5)
    xy = geometry.direction_to_ideal_mm(s, F_MM)
    off_axis = np.abs(s[:, 0]) > 1e-9
    assert np.all(np.sign(xy[off_axis, 0]) == -np.sign(s[off_axis, 0]))
    assert np.allclose(geometry.ideal_mm_to_direction(xy, F_MM), s)
    with pytest.raises(AnalysisError):
        geometry.direction_to_ideal_mm(np.array([[0.0, 0.0, -1.0]]), F_MM)


@pytest.mark.parametrize(
    "model",
    [BrownDistortion(), PolynomialDistortion(5, 10.9), ZernikeDistortion(10.9)],
    ids=["brown", "polynomial5", "zernike"],
)
def test_distortion_jacobians_match_finite_differences(model):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-7.0, 7.0, (20, 2))
    d = BROWN.copy() if isinstance(model, BrownDistortion) else rng.normal(0, 1e-3, model.n_params)
    e = 1e-6
    num_xy = np.stack(
        [(model.delta(xy + dv, d) - model.delta(xy - dv, d)) / (2 * e) for dv in np.eye(2) * e], -1
    )
    assert np.allclose(model.jac_xy(xy, d), num_xy, rtol=1e-6, atol=1e-10)
    jac = model.jac_params(xy, d)
    steps = 1e-6 / np.max(np.abs(jac), axis=(0, 1))  # moves points by ~1 nm
    num_p = np.stack(
        [
            (
                model.delta(xy, d + np.eye(len(d))[k] * h)
                - model.delta(xy, d - np.eye(len(d))[k] * h)
            )
            / (2 * h)
            for k, h in enumerate(steps)
        ],
        -1,
    )
    assert np.allclose(jac, num_p, rtol=1e-5, atol=1e-9 * np.max(np.abs(jac)))


def test_polynomial_and_zernike_leave_out_pinhole_and_mount_fields():
    rng = np.random.default_rng(1)
    radius, angle = np.sqrt(rng.uniform(0, 1, 200)), rng.uniform(0, 2 * np.pi, 200)
    xy = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])  # unit disk
    for model in (PolynomialDistortion(4, 1.0), ZernikeDistortion(1.0)):
        basis = model.jac_params(xy, np.zeros(model.n_params)).reshape(400, -1)
        x, y = xy.T
        for field in ((np.ones(200), 0 * x), (x, y), (-y, x), (x * x, x * y), (x * y, y * y)):
            target = np.column_stack(field).ravel()
            coef = np.linalg.lstsq(basis, target, rcond=None)[0]
            # exactly degenerate fields would leave ~1e-12; these leave a clear residual
            assert np.linalg.norm(basis @ coef - target) > 0.02 * np.linalg.norm(target)


def test_noise_free_fits_recover_truth(brown_data):
    _, s_nom, pixels = brown_data
    fit = fit_camera_model("brown", s_nom, pixels, SENSOR)
    assert fit.rms_px < 1e-6
    assert abs(fit.focal_mm - F_MM) < 1e-7
    assert np.allclose(fit.principal_point_px, PP, atol=1e-5)
    assert np.allclose(fit.misalignment_deg, MIS, atol=1e-8)
    assert np.allclose([fit.params[k] for k in ("k1", "p1", "p2")], BROWN[[0, 3, 4]], rtol=1e-4)
    for name, opts in (("polynomial", {"order": 5}), ("zernike", {}), ("partition", {})):
        other = fit_camera_model(name, s_nom, pixels, SENSOR, **opts)
        assert other.rms_px < 0.01
        assert abs(other.focal_mm - F_MM) < 2e-4


def test_poses_input_and_forward_inverse(brown_data):
    s_true, s_nom, pixels = brown_data
    poses = [dict(zip("UVW", p, strict=True)) for p in geometry.pose_for_direction(s_nom)]
    fit = fit_camera_model("brown", poses, pixels, SENSOR)
    assert np.allclose(fit.project(s_true), pixels, atol=1e-5)
    assert np.allclose(fit.project_nominal(s_nom), pixels, atol=1e-5)
    assert np.allclose(fit.inverse(pixels), s_true, atol=1e-9)
    assert np.allclose(fit.inverse(pixels, nominal=True), s_nom, atol=1e-9)
    ideal_px = PP + geometry.direction_to_ideal_mm(s_true, F_MM) / (PITCH_UM * 1e-3)
    assert np.allclose(fit.undistort(pixels), ideal_px, atol=1e-3)
    lut = fit.lookup_grid(9)
    assert lut.correction_x_px.shape == (9, 9)
    corner = np.array([[lut.x_px[-1], lut.y_px[-1]]])
    back = fit.distort_mm(
        (
            corner
            + [lut.correction_x_px[-1, -1], lut.correction_y_px[-1, -1]]
            - fit.principal_point_px
        )
        * fit.pitch_mm
    )
    assert np.allclose(fit.principal_point_px + back / fit.pitch_mm, corner, atol=1e-6)
    assert fit.to_dict()["model"] == "brown"


def test_opencv_export_matches_projectpoints(brown_data):
    s_true, s_nom, _ = brown_data
    dist = BROWN.copy()
    dist[5] = 0.0
    pixels = _forward(s_true, PP, dist)
    fit = fit_camera_model("brown", s_nom, pixels, SENSOR, fit_p3=False)
    k, d = fit.opencv()
    rvec = cv2.Rodrigues(np.eye(3))[0]
    pred, _ = cv2.projectPoints(geometry.to_opencv_frame(s_true), rvec, np.zeros(3), k, d)
    assert np.allclose(pred.reshape(-1, 2), pixels, atol=1e-4)
    poly = fit_camera_model("polynomial", s_nom, pixels, SENSOR)
    with pytest.raises(AnalysisError):
        poly.opencv()


def test_standard_errors_match_scatter(brown_data):
    s_true, s_nom, pixels = brown_data
    pulls, sigmas = [], []
    for seed in range(30):
        meas = pixels + np.random.default_rng(seed).normal(0, 0.2, pixels.shape)
        fit = fit_camera_model("brown", s_nom, meas, SENSOR, fit_p3=False)
        pulls.append((fit.focal_mm - F_MM) / fit.focal_sigma_mm)
        sigmas.append(fit.focal_sigma_mm)
        assert abs(fit.rms_px - 0.2) < 0.03
    # 30 samples: the std of unit-normal pulls lies in [0.48, 1.52] at 4 sigma
    assert 0.48 < np.std(pulls) < 1.52
    assert abs(np.mean(pulls)) < 4 / np.sqrt(30)
    known = fit_camera_model("brown", s_nom, meas, SENSOR, fit_p3=False, pixel_sigma_px=0.2)
    assert abs(known.focal_sigma_mm / sigmas[-1] - 0.2 / fit.rms_px) < 0.05


def test_fixed_principal_point_and_no_misalignment(brown_data):
    s_true, _, pixels = brown_data
    fit = fit_camera_model(
        "brown",
        s_true,
        pixels,
        SENSOR,
        fit_misalignment=False,
        principal_point_px=tuple(PP),
    )
    assert "cx_px" not in fit.param_names and "m_u_deg" not in fit.param_names
    assert abs(fit.focal_mm - F_MM) < 1e-7 and fit.rms_px < 1e-6


def test_partition_corrects_a_local_bump(brown_data):
    s_true, s_nom, pixels = brown_data
    bumped = pixels.copy()
    local = (pixels[:, 0] > 1762) & (pixels[:, 1] > 1762)  # one cell of the 4 x 4 grid
    bumped[local] += [0.8, -0.5]
    brown = fit_camera_model("brown", s_nom, bumped, SENSOR)
    part = fit_camera_model("partition", s_nom, bumped, SENSOR, merge_tol_px=0.3)
    assert part.rms_px < 0.5 * brown.rms_px
    assert 1 < part.partition.n_groups < 16  # similar neighbours merged, the bump kept apart
    merged_all = fit_camera_model("partition", s_nom, pixels, SENSOR, merge_tol_px=1.0)
    assert merged_all.partition.n_groups == 1


def test_bad_inputs_raise_typed_errors(brown_data):
    _, s_nom, pixels = brown_data
    with pytest.raises(AnalysisError, match="unknown camera model"):
        fit_camera_model("fisheye", s_nom, pixels, SENSOR)
    with pytest.raises(AnalysisError, match="pixels must be"):
        fit_camera_model("brown", s_nom, pixels[:-1], SENSOR)
    with pytest.raises(AnalysisError, match="unit vectors"):
        fit_camera_model("brown", s_nom * 2, pixels, SENSOR)
    with pytest.raises(AnalysisError, match="control points"):
        fit_camera_model("zernike", s_nom[:10], pixels[:10], SENSOR)
    with pytest.raises(AnalysisError, match="order"):
        fit_camera_model("polynomial", s_nom, pixels, SENSOR, order=7)
