"""The S-curve's Cramer-Rao bound helpers (`scan_bounds_px`, `pooled_bound_px`) on an analytic
truth: a pixel-integrated Gaussian, whose Fisher information is written here in closed form
(erf differences and their exact derivatives), not through the bound's own code."""

from __future__ import annotations

import analytic_star
import numpy as np
import pytest
from scipy.stats import norm

from station.analysis.cramer_rao import pooled_bound_px, scan_bounds_px
from station.analysis.epsf import build_reference_epsf

SIGMA = 0.55


@pytest.fixture(scope="module")
def reference():
    offs = -0.5 + np.arange(4) / 4
    dx, dy = (a.ravel() for a in np.meshgrid(offs, offs))
    imgs = np.array(
        [
            analytic_star.gauss_pixels(3 + a, 3 + b, 0, 0, 7, 7, SIGMA)
            for a, b in zip(dx, dy, strict=True)
        ]
    )
    return build_reference_epsf(imgs, dx, dy)


def _axis(centre_px, origin, n):
    """Pixel fractions of a unit Gaussian along one axis and their derivative in the centre."""
    edges = origin + np.arange(n + 1) - 0.5 - centre_px
    return np.diff(norm.cdf(edges / SIGMA)), -np.diff(norm.pdf(edges / SIGMA)) / SIGMA


def analytic_bound(x, y, col0, row0, size, flux_e, background_e, read_e):
    """Closed-form Fisher matrix over (x, y, flux, background), inverted: sigma_x, sigma_y px."""
    fx, dfx = _axis(x, col0, size)
    fy, dfy = _axis(y, row0, size)
    p = np.outer(fy, fx)
    columns = [flux_e * np.outer(fy, dfx), flux_e * np.outer(dfy, fx), p, np.ones_like(p)]
    d = np.stack([c.ravel() for c in columns])
    var = (flux_e * p + background_e).ravel() + read_e**2
    cov = np.linalg.inv((d / var) @ d.T)
    return np.sqrt(cov[0, 0]), np.sqrt(cov[1, 1])


def test_scan_bounds_match_the_closed_form_fisher_information(reference):
    gain, read_adu, flux_adu, bg_adu = 2.0, 3.0, 4000.0, 5.0
    col0, row0 = np.array([48.0, 10.0, 30.0]), np.array([58.0, 20.0, 30.0])
    xy = np.array([[50.13, 59.71], [12.4, 22.05], [np.nan, 32.0]])
    windows = np.array(
        [
            analytic_star.gauss_pixels(x, y, c, r, 5, 5, SIGMA, flux_adu) + bg_adu
            if np.isfinite(x)
            else np.zeros((5, 5))
            for (x, y), c, r in zip(xy, col0, row0, strict=True)
        ]
    )
    out = scan_bounds_px(reference, windows, col0, row0, xy, read_adu, gain)
    for k in range(2):
        # the reference ePSF of the same Gaussian: flux, background and bound to ~1e-7 (measured)
        assert out["flux_adu"][k] == pytest.approx(flux_adu, rel=1e-5)
        assert out["background_adu"][k] == pytest.approx(bg_adu, abs=1e-4)
        expected = analytic_bound(
            *xy[k], col0[k], row0[k], 5, flux_adu * gain, bg_adu * gain, read_adu * gain
        )
        assert out["sigma_px"][k] == pytest.approx(expected, rel=1e-5)
    assert np.all(np.isnan(out["sigma_px"][2]))  # no position, no bound
    assert pooled_bound_px(out["sigma_px"]) == pytest.approx(
        np.sqrt(np.mean(out["sigma_px"][:2] ** 2, axis=0)), rel=1e-12
    )
    # more light, a tighter bound: the bound scales as it must between the two noise regimes
    bright = scan_bounds_px(reference, 4 * windows, col0, row0, xy, read_adu, gain)["sigma_px"]
    assert np.all(bright[:2] < out["sigma_px"][:2] / 2) and np.all(bright[:2] > 0)


def test_pooled_bound_is_the_root_mean_square():
    sigma = np.array([[1.0, 2.0], [3.0, 2.0], [np.nan, np.nan]])
    assert pooled_bound_px(sigma) == pytest.approx([np.sqrt(5.0), 2.0])
