"""LMS and EKF focal-length estimators (He et al. eq. 3-7, 12)."""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis.camera_models import SensorGeometry
from station.analysis.focal_estimators import ekf_focal, lms_focal, star_pairs
from station.errors import AnalysisError

F_MM, PITCH_UM = 51.5, 6.59
PP = np.array([1171.0, 1169.5])
SENSOR = SensorGeometry(PITCH_UM, 2336, 2336, 51.0)  # centre (1167.5, 1167.5): the start


def _stars(n=60, seed=0, half_deg=8.0):
    """Random reference vectors in the field and their ideal pinhole image points (eq. 1)."""
    rng = np.random.default_rng(seed)
    t = np.tan(np.radians(rng.uniform(-half_deg, half_deg, (n, 2))))
    s = np.column_stack([t, np.ones(n)])
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    px = PP - F_MM * s[:, :2] / s[:, 2:3] / (PITCH_UM * 1e-3)
    # reference vectors in another frame: the estimators use only dot products
    c, sn = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]]) @ np.array(
        [[1, 0, 0], [0, c, -sn], [0, sn, c]]
    )
    return px, s @ rot.T


def test_star_pairs_subset_is_reproducible():
    assert len(star_pairs(10)) == 45
    a, b = star_pairs(100, 500, seed=3), star_pairs(100, 500, seed=3)
    # bit-exact: integer index pairs from a seeded draw: exact
    assert len(a) == 500 and np.array_equal(a, b) and np.all(a[:, 0] < a[:, 1])


def test_lms_recovers_noise_free_camera_and_converges_fast():
    px, v = _stars()
    est = lms_focal(px, v, SENSOR)
    assert est.converged and est.n_steps < 10
    assert abs(est.focal_mm - F_MM) < 1e-8
    assert np.allclose(est.principal_point_px, PP, atol=1e-5)
    assert est.history.shape == (est.n_steps + 1, 3) and est.history[0, 2] == 51.0


def test_lms_fixed_principal_point_eq12():
    px, v = _stars()
    est = lms_focal(px, v, SENSOR, tuple(PP), fix_principal_point=True)
    assert est.covariance.shape == (1, 1)
    assert abs(est.focal_mm - F_MM) < 1e-8
    # bit-exact: a fixed principal point is passed through: exact
    assert np.array_equal(est.principal_point_px, PP)


def test_ekf_converges_within_200_steps():
    px, v = _stars(80)
    est = ekf_focal(px, v, SENSOR, n_steps=200)
    assert len(est.history) == 201
    assert abs(est.focal_mm - F_MM) < 2e-4  # paper (ideal): 2.5 um
    assert np.allclose(est.principal_point_px, PP, atol=0.05)
    # the covariance shrank from P_0 and stays symmetric positive definite
    assert np.all(np.linalg.eigvalsh(0.5 * (est.covariance + est.covariance.T)) > 0)
    assert est.focal_sigma_mm < 1.0


def test_lms_sigma_matches_noise_scatter():
    errs, sig = [], []
    for seed in range(30):
        px, v = _stars(60, seed=seed)
        noisy = px + np.random.default_rng(100 + seed).normal(0, 0.2, px.shape)
        est = lms_focal(noisy, v, SENSOR, tuple(PP), fix_principal_point=True)
        errs.append(est.focal_mm - F_MM)
        sig.append(est.focal_sigma_mm)
    # unbiased within 4 standard errors of the mean; the propagated sigma matches the scatter
    # (30 samples: the ratio of a sample std to the true one lies in [0.48, 1.52] at 4 sigma)
    assert abs(np.mean(errs)) < 4 * np.std(errs) / np.sqrt(30)
    assert 0.48 < np.std(errs) / np.median(sig) < 1.52


def test_bad_inputs():
    px, v = _stars(10)
    with pytest.raises(AnalysisError):
        lms_focal(px[:2], v[:2], SENSOR, (0, 0))
    with pytest.raises(AnalysisError):
        ekf_focal(px, v[:-1], SENSOR, (0, 0))


@pytest.mark.parametrize("noise_px", [0.2, 0.05])
def test_ekf_sigma_matches_noise_scatter_over_seeds(noise_px):
    """The EKF's own P (pairs taken as independent, 0.2 px assumed) was 7.2x optimistic at 0.2 px
    and 1.8x at 0.05 px; the reported covariance now propagates the pixel sigma estimated from
    the residuals through the correlated pairs."""
    errs, sig, pixel = [], [], []
    for seed in range(30):
        px, v = _stars(60, seed=seed)
        noisy = px + np.random.default_rng(100 + seed).normal(0, noise_px, px.shape)
        est = ekf_focal(noisy, v, SENSOR)
        errs.append([est.focal_mm - F_MM, *(est.principal_point_px - PP)])
        sig.append([est.focal_sigma_mm, *est.principal_point_sigma_px])
        pixel.append(est.pixel_sigma_px)
    errs, sig = np.array(errs), np.array(sig)
    # 30 samples: the ratio of a sample std to the true one lies in [0.48, 1.52] at 4 sigma
    ratio = np.std(errs, axis=0) / np.median(sig, axis=0)
    assert np.all((0.48 < ratio) & (ratio < 1.52)), ratio
    # the pixel sigma is the data's: 60 stars x 2 coordinates, ~7 % spread per seed
    assert abs(np.median(pixel) / noise_px - 1) < 0.1
