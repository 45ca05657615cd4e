"""`resampling` converges on at least 99.9 % of noisy windows from SNR 10 to 2000 (issue 10, E).

The paper's optics from the simulator (10 um pixels, fill 0.81, F/1.2, defocus 0.6 wave), the
reference from the M = 4 grid, 5 x 5 windows at 200 random sub-pixel positions, 3000 windows per
SNR with independent shot + read noise (fixed seeds). At high SNR the sinc-resampled reference is
far from exact (chi2 per pixel >> 1): that is where the reweighted fit used to oscillate and
flag 5-23 % of the windows.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_backend.optics import OpticsSpec
from sim_backend.spot import PixelSpec, SpotRenderer, grid_images
from station.analysis.centroid import NoiseModel
from station.analysis.centroiders import make_centroider
from station.analysis.epsf import build_reference_epsf

X0 = Y0 = 100
N_WINDOWS = 3000
READ_E, BG_E, BIAS_ADU = 5.0, 20.0, 100.0  # gain 1 e-/ADU, no saturation


@pytest.fixture(scope="module")
def bench():
    rend = SpotRenderer(OpticsSpec(1.2, (600.0,), (1.0,), {4: 0.6}), PixelSpec(10.0, 0.81))
    imgs, dx, dy = grid_images(rend, X0, Y0, (X0 - 3, Y0 - 3, 7, 7), 1e5)
    pos = np.random.default_rng(5).uniform(-0.5, 0.5, (200, 2))
    units = np.array([rend.render(X0 + a, Y0 + b, (X0 - 2, Y0 - 2, 5, 5), 1.0) for a, b in pos])
    return build_reference_epsf(imgs, dx, dy), units / units.sum(axis=(1, 2))[:, None, None], pos


def noisy_windows(units, pos, snr, seed):
    """Windows (ADU) with the star flux set for ``snr`` over the 5 x 5 window, true (x, y)."""
    rng = np.random.default_rng(seed)
    c = 25 * (BG_E + READ_E**2)
    star_e = (snr**2 + np.sqrt(snr**4 + 4 * snr**2 * c)) / 2
    idx = np.arange(N_WINDOWS) % len(units)
    mean_e = units[idx] * star_e + BG_E
    e = rng.poisson(mean_e) + rng.normal(0.0, READ_E, mean_e.shape)
    return e + BIAS_ADU, X0 + pos[idx, 0], Y0 + pos[idx, 1]


@pytest.mark.parametrize("weighted", [True, False], ids=["noise-weighted", "unweighted"])
@pytest.mark.parametrize("snr", [10, 100, 2000])
def test_resampling_converges_from_snr_10_to_2000(bench, snr, weighted):
    reference, units, pos = bench
    noise = NoiseModel(READ_E, 1.0, BIAS_ADU) if weighted else None
    cen = make_centroider("resampling", reference, noise=noise)
    win, tx, ty = noisy_windows(units, pos, snr, seed=snr)
    res = cen(win, X0 - 2, Y0 - 2)
    n_bad = int((~res.ok).sum())
    print(f"\nSNR {snr} {'weighted' if weighted else 'unweighted'}: {n_bad} of {N_WINDOWS} not ok")
    assert n_bad <= N_WINDOWS // 1000
    # converged to something sensible: error within the method's systematic (~0.006 px) plus
    # a few standard errors, never a window flagged good but left wandering
    err = np.hypot(res.x_px - tx, res.y_px - ty)[res.ok]
    assert np.sqrt(np.mean(err**2)) <= 0.012 + 2 * np.median(res.sigma_x_px + res.sigma_y_px)
