"""Targets of He et al. 2011 (SEEDS.md section B), against the simulator's own forward model.

The control points are made with `sim_backend.geometry` (an independent implementation of the
conventions); the station's analysis only sees nominal directions and noisy pixels.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_backend.geometry import (
    CameraTruth,
    DistortionSpec,
    project,
    ring_images_px,
    star_direction_sensor,
)
from station.analysis import geometry
from station.analysis.camera_fit import fit_camera_model
from station.analysis.camera_models import SensorGeometry
from station.analysis.camera_selection import select_model
from station.analysis.focal_estimators import ekf_focal, lms_focal
from station.analysis.principal_point import fit_concentric_circles, rotation_method
from tests import shipped
from tests.shipped import HE_FOCAL_MM, HE_MISALIGNMENT_DEG, HE_PRINCIPAL_OFFSET_PX, HE_WIDTH_PX

F_MM, N_PX = HE_FOCAL_MM, HE_WIDTH_PX  # the He sensor
PITCH_UM = 2 * F_MM * np.tan(np.radians(8.5)) / N_PX * 1e3  # the paper's 17 deg field
HE_DISTORTION = DistortionSpec(**shipped.HE_DISTORTION)
HE_TRUTH = CameraTruth(F_MM, PITCH_UM, N_PX, N_PX, HE_PRINCIPAL_OFFSET_PX, HE_DISTORTION)
MISALIGNMENT_DEG = HE_MISALIGNMENT_DEG
SENSOR = SensorGeometry(PITCH_UM, N_PX, N_PX, 51.0)  # focal length: the fits' start
MAX_PAIRS = 30000


def control_points(truth: CameraTruth, grid: int = 31, margin_px: float = 20.0):
    """Nominal directions [n, 3] and true pixels [n, 2] of a grid x grid field of stage poses.

    The grid is laid out in ideal image coordinates, so the distorted points stay on the array.
    """
    half_w = ((truth.width_px - 1) / 2 - margin_px) * truth.pitch_mm
    half_h = ((truth.height_px - 1) / 2 - margin_px) * truth.pitch_mm
    gx, gy = np.meshgrid(np.linspace(-half_w, half_w, grid), np.linspace(-half_h, half_h, grid))
    ideal = np.column_stack([gx.ravel(), gy.ravel()])
    wanted = np.column_stack([-ideal, np.full(len(ideal), truth.focal_mm)])
    wanted /= np.linalg.norm(wanted, axis=1, keepdims=True)
    poses = [{"U": u, "V": v, "W": 0.0} for u, v, _ in geometry.pose_for_direction(wanted)]
    s_true = np.array([star_direction_sensor(p, MISALIGNMENT_DEG) for p in poses])
    s_nominal = np.array([star_direction_sensor(p) for p in poses])
    pixels = np.column_stack(project(s_true, truth))
    assert np.all((pixels > -0.5) & (pixels < truth.width_px - 0.5))
    return s_nominal, pixels, poses


@pytest.fixture(scope="module")
def he_points():
    return control_points(HE_TRUTH)


def noisy(pixels: np.ndarray, seed: int, sigma_px: float = 0.2) -> np.ndarray:
    return pixels + np.random.default_rng(seed).normal(0.0, sigma_px, pixels.shape)


def test_ideal_pinhole_no_noise_recovers_focal(he_points):
    truth = CameraTruth(F_MM, PITCH_UM, N_PX, N_PX, (3.5, 2.0))
    s_nom, pixels, _ = control_points(truth)
    lms = lms_focal(pixels, s_nom, SENSOR, max_pairs=MAX_PAIRS)
    ekf = ekf_focal(pixels, s_nom, SENSOR, max_pairs=MAX_PAIRS)
    # paper: 51.4928 (LMS) and 51.4975 (EKF), i.e. 7.2 and 2.5 um off
    assert abs(lms.focal_mm - F_MM) < 1e-6
    assert np.allclose(lms.principal_point_px, truth.principal_point_px, atol=1e-4)
    assert abs(ekf.focal_mm - F_MM) < 2.5e-4
    assert np.allclose(ekf.principal_point_px, truth.principal_point_px, atol=0.05)


def test_classic_pinhole_estimate_is_biased_by_distortion(he_points):
    s_nom, pixels, _ = he_points
    meas = noisy(pixels, seed=1)
    lms = lms_focal(meas, s_nom, SENSOR, max_pairs=MAX_PAIRS)
    ekf = ekf_focal(meas, s_nom, SENSOR, max_pairs=MAX_PAIRS)
    # paper: +82 um; outward (positive k1) distortion inflates f by tens of micrometres
    for est in (lms, ekf):
        assert 20e-3 < est.focal_mm - F_MM < 150e-3


def _distortion_first_errors_um(s_nom, pixels, seed, truth, focal_guess_mm=51.0):
    meas = noisy(pixels, seed)
    sensor = SensorGeometry(truth.pitch_um, truth.width_px, truth.height_px, focal_guess_mm)
    fit = fit_camera_model("brown", s_nom, meas, sensor)
    corrected = fit.undistort(meas)
    pp = fit.principal_point_px
    lms, ekf = (
        estimator(
            corrected,
            s_nom,
            sensor,
            pp,
            fix_principal_point=True,
            max_pairs=MAX_PAIRS,
            seed=seed,
        )
        for estimator in (lms_focal, ekf_focal)
    )
    return (lms.focal_mm - truth.focal_mm) * 1e3, (ekf.focal_mm - truth.focal_mm) * 1e3


def test_distortion_first_median_focal_error_20_seeds(he_points):
    s_nom, pixels, _ = he_points
    errs = np.array([_distortion_first_errors_um(s_nom, pixels, s, HE_TRUTH) for s in range(20)])
    median_lms, median_ekf = np.median(np.abs(errs), axis=0)
    # paper: 3.1 um (LMS), 2.2 um (EKF)
    assert median_lms <= 3.1
    assert median_ekf <= 3.1
    # the estimates scatter about the truth, not about a bias
    assert abs(np.mean(errs[:, 0])) < 4 * np.std(errs[:, 0]) / np.sqrt(len(errs)) + 0.5


def test_other_sensor_25deg_1024px_opposite_distortion():
    f_mm = 20.0
    pitch_um = 2 * f_mm * np.tan(np.radians(12.5)) / 1024 * 1e3
    spec = DistortionSpec(k1=-2.0e-4, k2=-3.0e-7, k3=0.0, p1=2.0e-5, p2=1.5e-5, p3=0.0)
    truth = CameraTruth(f_mm, pitch_um, 1024, 1024, (-4.0, 6.0), spec)
    s_nom, pixels, _ = control_points(truth, grid=25, margin_px=15.0)
    sensor = SensorGeometry(pitch_um, 1024, 1024, 19.5)
    classic = lms_focal(noisy(pixels, 3), s_nom, sensor, max_pairs=MAX_PAIRS)
    assert classic.focal_mm - f_mm < -5e-3  # inward distortion biases f low
    errs = np.array([_distortion_first_errors_um(s_nom, pixels, s, truth, 19.5) for s in range(8)])
    assert np.median(np.abs(errs)) < 0.5 * abs(classic.focal_mm - f_mm) * 1e3
    assert np.median(np.abs(errs)) < 3.0
    fit = fit_camera_model("brown", s_nom, noisy(pixels, 4), sensor)
    assert np.all(
        np.abs(fit.principal_point_px - truth.principal_point_px)
        < 4 * fit.principal_point_sigma_px + 0.05
    )
    assert fit.rms_px < 0.2 * 1.1


CANDIDATES = (
    ("pinhole", "pinhole", {}),
    ("brown", "brown", {}),
    ("polynomial3", "polynomial", {"order": 3}),
    ("polynomial5", "polynomial", {"order": 5}),
    ("zernike", "zernike", {}),
)


def test_model_selection_brown_truth_picks_brown_or_richer(he_points):
    s_nom, pixels, _ = he_points
    sel = select_model(s_nom, noisy(pixels, 5), SENSOR, CANDIDATES, folds=4)
    table = {row["model"]: row["heldout_rms_px"] for row in sel.table()}
    assert sel.best_label != "pinhole"
    assert table["pinhole"] > 1.5 * table["brown"]
    assert sel.best.heldout_rms_px < 0.2 * 1.05


def test_model_selection_outside_brown_picks_polynomial_or_zernike(he_points):
    s_nom, _, poses = he_points
    s_true = np.array([star_direction_sensor(p, MISALIGNMENT_DEG) for p in poses])
    x_mm, y_mm = (-F_MM * s_true[:, k] / s_true[:, 2] for k in (0, 1))
    xd, yd = (np.column_stack(project(s_true, HE_TRUTH)) - HE_TRUTH.principal_point_px).T
    # trefoil field dx + i dy = a (x - i y)^3 / R^2, 1 px at the array corner: not in eq. 8
    norm_mm = 0.5 * np.hypot(N_PX, N_PX) * HE_TRUTH.pitch_mm
    trefoil = 1.0 * HE_TRUTH.pitch_mm * (x_mm - 1j * y_mm) ** 3 / norm_mm**3
    pixels = HE_TRUTH.principal_point_px + np.column_stack(
        [xd + trefoil.real / HE_TRUTH.pitch_mm, yd + trefoil.imag / HE_TRUTH.pitch_mm]
    )
    sel = select_model(s_nom, noisy(pixels, 6), SENSOR, CANDIDATES, folds=4)
    table = {row["model"]: row["heldout_rms_px"] for row in sel.table()}
    assert sel.best_label in ("polynomial3", "polynomial5", "zernike")
    assert table["brown"] > 1.2 * sel.best.heldout_rms_px
    assert sel.best.heldout_rms_px < 0.2 * 1.05


def test_paper_ring_simulation_principal_point():
    """Rings at 10 px radial spacing about the principal point, distortion and noise: the 20 rings
    nearest the centre give the principal point (paper: (3.4939, 1.9970) for (3.5, 2.0))."""
    rng = np.random.default_rng(7)
    cx, cy = HE_TRUTH.principal_point_px
    ideal = ring_images_px(HE_TRUTH, F_MM, np.arange(10.0, 201.0, 10.0), 72)
    rings = [px + rng.normal(0.0, 0.2, px.shape) for px in ideal]
    fit = fit_concentric_circles(rings)
    offset = fit.centre_px - geometry.array_centre_px(N_PX, N_PX)
    assert np.all(np.abs(offset - (3.5, 2.0)) < 0.05)
    assert np.all(np.abs(offset - (3.5, 2.0)) < 5 * fit.centre_sigma_px + 0.01)


def test_rotation_method_through_stage_rolls():
    """Rolling about the platform axis: the ring centre is the roll-axis image, f * misalignment
    away from the principal point; removing that offset gives the principal point."""
    rng = np.random.default_rng(8)
    rings = []
    for tilt_deg in (0.5, 1.0, 1.5, 2.0):
        poses = [geometry.body_roll_pose(tilt_deg, 0.0, r) for r in np.arange(0.0, 360.0, 10.0)]
        s = np.array([star_direction_sensor(dict(zip("UVW", p)), MISALIGNMENT_DEG) for p in poses])
        px = np.column_stack(project(s, HE_TRUTH))
        rings.append(px + rng.normal(0.0, 0.2, px.shape))
    res = rotation_method(rings, MISALIGNMENT_DEG, F_MM, PITCH_UM)
    pp = np.array(HE_TRUTH.principal_point_px)
    assert np.linalg.norm(res.roll_centre_px - pp) > 5.0  # 0.05 deg at 51.5 mm: ~8 px
    assert np.all(np.abs(res.principal_point_px - pp) < 0.1)
