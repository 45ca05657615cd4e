"""Circle fits and the image-plane rotation method."""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis.principal_point import (
    fit_circle,
    fit_circle_kasa,
    fit_concentric_circles,
    rotation_method,
)
from station.errors import AnalysisError


def _ring(centre, radius, n=40, sigma=0.0, seed=0, arc=2 * np.pi):
    phi = np.linspace(0, arc, n, endpoint=False)
    pts = np.asarray(centre) + radius * np.column_stack([np.cos(phi), np.sin(phi)])
    return pts + np.random.default_rng(seed).normal(0, sigma, pts.shape)


def test_exact_circle():
    for fit in (fit_circle_kasa(_ring((10.0, -3.0), 50.0)), fit_circle(_ring((10.0, -3.0), 50.0))):
        assert np.allclose(fit.centre_px, (10.0, -3.0)) and np.isclose(fit.radius_px, 50.0)


def test_geometric_fit_on_short_noisy_arc_unbiased_with_right_sigma():
    errs, sig = [], []
    for seed in range(40):
        geo = fit_circle(_ring((0.0, 0.0), 100.0, 30, sigma=0.5, seed=seed, arc=np.pi / 2))
        errs.append(geo.radius_px - 100.0)
        sig.append(geo.radius_sigma_px)
    assert abs(np.mean(errs)) < 4 * np.std(errs) / np.sqrt(40)
    assert 0.5 < np.std(errs) / np.median(sig) < 1.5  # 40 samples: ~4 sigma band


def test_concentric_fit_and_rotation_offset():
    rings = [_ring((5.0, 7.0), r, 36, 0.2, seed=k) for k, r in enumerate((20.0, 40.0, 60.0))]
    fit = fit_concentric_circles(rings)
    assert np.all(np.abs(fit.centre_px - (5.0, 7.0)) < 4 * fit.centre_sigma_px)
    assert fit.radii_px.shape == (3,)
    res = rotation_method(rings, (0.05, -0.03, 0.2), 51.5, 6.59)
    assert np.allclose(res.principal_point_px + res.axis_offset_px, res.roll_centre_px)
    with pytest.raises(AnalysisError):
        rotation_method(rings, (0.05, 0.0, 0.0))
    with pytest.raises(AnalysisError):
        fit_circle_kasa(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))
