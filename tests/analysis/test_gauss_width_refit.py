"""The Gaussian centroider on an undersampled spot at a pixel edge: its free width is not
identified there, and a frame whose width collapses is fitted again with the batch's width
(`GaussCentroider`, docs/study.md "Random error").

Truth: a pixel-integrated Gaussian (`analytic_star`, not the centroider's erf model) with
Poisson and read noise from a fixed seed."""

import numpy as np
import pytest

from station.analysis.centroid import NoiseModel
from station.analysis.centroid_fit import GaussCentroider
from tests.analysis import analytic_star

GAIN_E_PER_ADU = 1.0
READ_NOISE_ADU = 2.0
FLUX_ADU = 3700.0
N_FRAMES = 2000


def _frames(x_px, sigma_px, seed):
    """`N_FRAMES` noisy 5 x 5 windows of one star at (x_px, 2.3) px, window origin (0, 0)."""
    clean = analytic_star.gauss_pixels(x_px, 2.3, 0, 0, 5, 5, sigma_px, FLUX_ADU) + 5.0
    rng = np.random.default_rng(seed)
    photons = rng.poisson(np.broadcast_to(clean * GAIN_E_PER_ADU, (N_FRAMES, 5, 5)))
    return photons / GAIN_E_PER_ADU + rng.normal(0.0, READ_NOISE_ADU, (N_FRAMES, 5, 5))


def _fit(windows):
    fitter = GaussCentroider(NoiseModel(READ_NOISE_ADU, GAIN_E_PER_ADU))
    zeros = np.zeros(len(windows))
    return fitter(windows, zeros, zeros)


def _refit_disabled(monkeypatch):
    """The same fitter with the refit switched off: no width counts as collapsed."""
    monkeypatch.setattr("station.analysis.centroid_fit.WIDTH_COLLAPSE_MADS", np.inf)


def test_a_collapsed_width_is_refitted_and_the_outliers_go(monkeypatch):
    """0.1 px from the edge between pixels 2 and 3 (measured with seed 4: 441 of 2000 frames
    refitted; frames beyond 6 robust sigmas 396 -> 0, x scatter 0.027 -> 0.009 px)."""
    x_px = 2.6
    windows = _frames(x_px, 0.29, seed=4)
    refit = _fit(windows)
    _refit_disabled(monkeypatch)
    free = _fit(windows)
    assert free.constrained is not None and not free.constrained.any()
    n_constrained = int(refit.constrained.sum())
    assert 0 < n_constrained < 0.5 * N_FRAMES
    free_err, refit_err = free.x_px - x_px, refit.x_px - x_px
    spread = 1.4826 * np.median(np.abs(refit_err - np.median(refit_err)))
    # the free fit's outliers (beyond 6 robust sigmas) are collapsed frames, and they go
    free_outliers = np.abs(free_err - np.median(free_err)) > 6 * spread
    refit_outliers = np.abs(refit_err - np.median(refit_err)) > 6 * spread
    assert free_outliers.sum() > 0.1 * n_constrained
    assert np.all(refit.constrained[free_outliers])
    assert refit_outliers.sum() < 0.1 * free_outliers.sum()
    assert np.std(refit_err) < 0.5 * np.std(free_err)
    assert abs(np.mean(refit_err)) < 0.5 * abs(np.mean(free_err))
    unchanged = ~refit.constrained
    np.testing.assert_allclose(refit.x_px[unchanged], free.x_px[unchanged], rtol=0, atol=1e-12)


@pytest.mark.parametrize("x_px, sigma_px", [(2.5, 1.0), (2.0, 0.6)])
def test_no_refit_where_the_width_is_identified(x_px, sigma_px):
    """A sampled spot (sigma 0.6 or 1 px), on a pixel edge or centre: no frame's width
    collapses, so the fit is the free one everywhere (an undersampled spot of sigma 0.29 px
    near a pixel centre has about 1 % of its frames refitted)."""
    result = _fit(_frames(x_px, sigma_px, seed=5))
    assert not result.constrained.any()
