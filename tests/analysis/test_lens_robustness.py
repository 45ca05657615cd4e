"""No lens crashes the calibration: pinhole, purely radial and radial + decentring lenses.

Control points come from an independent forward model written here (eq. 1 pinhole, eq. 8 written
out, then pixels); the analysis only sees nominal directions and noisy pixels.
"""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis import geometry
from station.analysis.camera_fit import fit_camera_model
from station.analysis.camera_models import SensorGeometry
from station.analysis.camera_selection import DEFAULT_CANDIDATES, fit_selected_model, select_model
from station.analysis.principal_point import circle_method_bias_px, rotation_method
from station.errors import AnalysisError

F_MM, PITCH_UM, N_PX = 51.5, 6.59, 2336
SENSOR = SensorGeometry(PITCH_UM, N_PX, N_PX, 51.0)
MIS_DEG = (0.05, -0.03, 0.2)
PP_PX = np.array([(N_PX - 1) / 2 + 3.5, (N_PX - 1) / 2 + 2.0])
NOISE_PX = 0.1
LENSES = {  # (k1, k2, k3, p1, p2, p3), mm units
    "pinhole": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "radial": (2.0e-5, 2.9e-9, 1.0e-14, 0.0, 0.0, 0.0),
    "radial_decentring": (2.0e-5, 2.9e-9, 1.0e-14, -1.2e-5, -1.0e-5, -1.0e-3),
}


def _lens_points(lens: str, n_side: int = 15, half_deg: float = 8.0):
    """Nominal directions [n, 3] and true pixels [n, 2] of an n_side^2 grid of field angles."""
    a = np.radians(np.linspace(-half_deg, half_deg, n_side))
    tx, ty = np.meshgrid(np.tan(a), np.tan(a))
    s_true = np.column_stack([tx.ravel(), ty.ravel(), np.ones(tx.size)])
    s_true /= np.linalg.norm(s_true, axis=1, keepdims=True)
    s_nom = s_true @ geometry.rotation_uvw(*MIS_DEG).T
    x, y = -F_MM * s_true[:, 0] / s_true[:, 2], -F_MM * s_true[:, 1] / s_true[:, 2]
    k1, k2, k3, p1, p2, p3 = LENSES[lens]
    r2 = x * x + y * y
    radial = k1 * r2 + k2 * r2**2 + k3 * r2**3
    dx = x * radial + (p1 * (r2 + 2 * x * x) + 2 * p2 * x * y) * (1 + p3 * r2)
    dy = y * radial + (2 * p1 * x * y + p2 * (r2 + 2 * y * y)) * (1 + p3 * r2)
    pixels = PP_PX + np.column_stack([x + dx, y + dy]) / (PITCH_UM * 1e-3)
    return s_nom, pixels


def _noisy(pixels: np.ndarray, seed: int) -> np.ndarray:
    return pixels + np.random.default_rng(seed).normal(0.0, NOISE_PX, pixels.shape)


@pytest.mark.parametrize("lens", list(LENSES))
def test_brown_fit_never_raises_and_fixes_p3_only_without_decentring(lens):
    s_nom, pixels = _lens_points(lens)
    fixed, pulls = 0, []
    for seed in range(20):
        fit = fit_camera_model("brown", s_nom, _noisy(pixels, seed), SENSOR)
        if "p3" in fit.fixed_parameters:
            fixed += 1
            assert (
                "p3" not in fit.param_names
                and fit.distortion.coefficients(fit.distortion_params)[5] == 0.0
            )
            assert fit.to_dict()["fixed_parameters"]["p3"].startswith("undetermined")
        else:
            assert "p3" in fit.param_names
        pulls.append((fit.focal_mm - F_MM) / fit.focal_sigma_mm)
        assert abs(fit.rms_px - NOISE_PX) < 0.02
    if lens == "radial_decentring":
        assert fixed == 0  # p1, p2 are hundreds of sigma from 0: p3 stays free
    else:
        # p3 is freed by chance with probability 0.27 % per draw: 3 of 20 has p < 3e-5
        assert fixed >= 18
    # the focal length is unbiased either way: 20 unit-normal pulls, 4-sigma bounds
    assert abs(np.mean(pulls)) < 4 / np.sqrt(20)
    assert np.max(np.abs(pulls)) < 5.0


def test_partition_on_a_radial_lens_fixes_p3_in_its_global_fit():
    s_nom, pixels = _lens_points("radial")
    fit = fit_camera_model("partition", s_nom, _noisy(pixels, 0), SENSOR)
    assert "p3" in fit.fixed_parameters and fit.partition is not None
    assert fit.rms_px < 1.1 * NOISE_PX


def test_every_default_candidate_fits_a_radial_lens():
    s_nom, pixels = _lens_points("radial")
    sel = select_model(s_nom, _noisy(pixels, 1), SENSOR, folds=3)
    assert sel.dropped == {}
    assert {s.label for s in sel.scores} == {label for label, _, _ in DEFAULT_CANDIDATES}
    fixed = {s.label for s in sel.scores if s.fixed_parameters}
    assert fixed == {"brown", "partition", "brown+spline"}
    assert sel.best.heldout_rms_px < 1.1 * NOISE_PX
    # forcing a model that is not the pick still works
    fit = fit_selected_model(
        sel,
        "polynomial3",
        s_nom,
        _noisy(pixels, 1),
        SENSOR,
    )
    assert fit.name == "polynomial" and fit.rms_px < 1.1 * NOISE_PX


def test_a_candidate_that_cannot_be_fitted_is_dropped_with_its_reason():
    s_nom, pixels = _lens_points("radial", n_side=4)  # 16 points: too few for polynomial5
    meas = _noisy(pixels, 2)
    geometry_args = dict(sensor=SENSOR)
    candidates = (
        ("pinhole", "pinhole", {}),
        ("brown", "brown", {}),
        ("polynomial5", "polynomial", {"order": 5}),
    )
    sel = select_model(s_nom, meas, candidates=candidates, folds=4, **geometry_args)
    assert set(sel.dropped) == {"polynomial5"}
    assert "control points" in sel.dropped["polynomial5"]
    assert sel.best_label in ("pinhole", "brown")
    with pytest.raises(AnalysisError, match="'polynomial5' cannot be fitted.*control points"):
        fit_selected_model(sel, "polynomial5", s_nom, meas, **geometry_args)
    # a forced model that is not a candidate and fails is named too
    with pytest.raises(AnalysisError, match="'zernike' cannot be fitted"):
        fit_selected_model(sel, "zernike", s_nom, meas, **geometry_args)
    with pytest.raises(AnalysisError, match="no camera model could be fitted.*polynomial5"):
        select_model(s_nom, meas, candidates=candidates[2:], folds=4, **geometry_args)


def _tilted_prism_pixels(s_sensor, prism_per_mm=0.0, tilt_u_deg=0.0, ftheta=0.0):
    """Pixels [n, 2] of sensor-frame directions [n, 3] through a lens outside Brown: the ray
    through the pinhole meets a detector tilted by `tilt_u_deg` about x (coordinates along the
    tilted plane), a blend ``ftheta`` of f-theta radial mapping, a thin prism (s, s) r^2 mm."""
    rt = geometry.rot_x(tilt_u_deg)
    normal, p0 = rt @ [0.0, 0.0, 1.0], np.array([0.0, 0.0, -F_MM])
    t = (normal @ p0) / (-s_sensor @ normal)
    x, y = ((-s_sensor * t[:, None] - p0) @ rt)[:, :2].T
    r = np.hypot(x, y)
    scale = 1 - ftheta + ftheta * F_MM * np.arctan(r / F_MM) / np.maximum(r, 1e-12)
    x, y = x * scale + prism_per_mm * r**2, y * scale + prism_per_mm * r**2
    return PP_PX + np.column_stack([x, y]) / (PITCH_UM * 1e-3)


@pytest.mark.parametrize(
    "lens, low_px, high_px",
    [
        ({}, 0.0, 0.07),
        ({"prism_per_mm": 5.5e-5}, 0.1, 0.25),  # 1 px at the corner
        ({"tilt_u_deg": 0.05}, 0.05, 0.15),
        ({"prism_per_mm": 5.5e-5, "tilt_u_deg": 0.05, "ftheta": 0.5}, 0.1, 0.4),
    ],
    ids=["pinhole", "prism", "tilt", "ftheta_prism_tilt"],
)
def test_circle_centre_bias_on_lenses_outside_brown(lens, low_px, high_px):
    """Noise-free roll circles of the default plan (radii 300, 600, 900 px, +-25 deg, 11 steps):
    the fitted centre misses the roll-axis image by the amounts docs/results.md states."""

    def true_pixels(s_nominal):
        return _tilted_prism_pixels(geometry.apply_misalignment(s_nominal, MIS_DEG), **lens)

    rings, ring_directions = [], []
    for radius_px in (300, 600, 900):
        v_deg = -np.degrees(np.arctan(radius_px * PITCH_UM * 1e-3 / F_MM))
        poses = [geometry.body_roll_pose(0.0, v_deg, r) for r in np.linspace(-25, 25, 11)]
        s_nom = geometry.star_directions_sensor([dict(zip("UVW", p)) for p in poses])
        ring_directions.append(s_nom)
        rings.append(true_pixels(s_nom))
    bias_px = rotation_method(rings).roll_centre_px - true_pixels(np.array([[0.0, 0.0, 1.0]]))[0]
    print(lens, np.round(bias_px, 3))
    assert low_px <= np.max(np.abs(bias_px)) <= high_px

    # the station estimates that bias itself, from the camera model it fitted to the field
    # points (selected as in a run, no mounting prior: the pixel map it uses is gauge-free;
    # 15 x 15 points with 0.03 px noise, about a 20-frame average's)
    s_grid, _ = _lens_points("pinhole")
    noise = np.random.default_rng(3).normal(0.0, 0.03, (len(s_grid), 2))
    grid_px = true_pixels(s_grid) + noise
    geometry_args = dict(sensor=SENSOR)
    selection = select_model(s_grid, grid_px, **geometry_args)
    fit = fit_selected_model(selection, selection.best_label, s_grid, grid_px, **geometry_args)
    estimated_px = circle_method_bias_px(fit.project_nominal, ring_directions)
    print(selection.best_label, np.round(estimated_px, 3))
    # the estimate's scatter over noise draws (and the model each draw selects) is at most
    # 0.018 px (10 seeds, the f-theta + prism + tilt lens): 4 sigma
    assert np.max(np.abs(estimated_px - bias_px)) < 0.075
