"""Model-free registration of the reference grid (`station.analysis.epsf_register`) against
analytic truth: grid images with known stage errors, rendered by code written here (a
pixel-integrated Gaussian, and Fraunhofer diffraction through a pupil with trefoil, which the
pupil model's Noll set cannot represent), never by station code."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import erf

from station.analysis.epsf_register import WIDE_PRIOR_PX, register_grid_offsets

M = 4
WINDOW = 7
STAGE_PX = 0.006  # 1 sigma, the Cao et al. stage (0.06 um on 10 um pixels)


def grid():
    offsets = -0.5 + np.arange(M) / M
    dx, dy = (a.ravel() for a in np.meshgrid(offsets, offsets))
    return dx, dy


def stage_errors(seed: int, sigma_px: float = STAGE_PX):
    rng = np.random.default_rng(seed)
    e = rng.normal(0.0, sigma_px, (2, M * M))
    return e - e.mean(axis=1, keepdims=True)


def gaussian_image(x0: float, y0: float, sigma_px: float, flux: float = 1e5) -> np.ndarray:
    """Gaussian integrated over each pixel of a WINDOW px window, star at (x0, y0) px from the
    window centre."""
    edges = np.arange(WINDOW + 1) - 0.5 - (WINDOW - 1) / 2
    fx = 0.5 * np.diff(erf((edges - x0) / (np.sqrt(2) * sigma_px)))
    fy = 0.5 * np.diff(erf((edges - y0) / (np.sqrt(2) * sigma_px)))
    return flux * fy[:, None] * fx[None, :]


def diffraction_images(offsets_px, defocus_waves=0.6, trefoil_waves=0.04, flux=4e5):
    """Monochromatic Fraunhofer PSF of a circular pupil, lambda F = 0.072 px (600 nm, F/1.2, 10
    um pixels), phase = defocus (Noll 4) + vertical trefoil (Noll 9, sqrt(8) rho^3 sin 3 theta)
    in waves RMS; integrated over a 0.9 px square active area and shifted in the Fourier
    domain; WINDOW px windows, star at the given offsets from the window centre."""
    q = 32  # samples per px
    n = q * 24
    lam_f_px = 0.6 * 1.2 / 10.0
    radius = n / (q * lam_f_px) / 2.0
    idx = (np.arange(n) - n // 2) / radius
    yy, xx = np.meshgrid(idx, idx, indexing="ij")
    rho, theta = np.hypot(xx, yy), np.arctan2(yy, xx)
    phase = defocus_waves * np.sqrt(3) * (2 * rho**2 - 1)
    phase += trefoil_waves * np.sqrt(8) * rho**3 * np.sin(3 * theta)
    field = np.where(rho <= 1, np.exp(2j * np.pi * phase), 0)
    psf = np.abs(np.fft.fft2(np.fft.ifftshift(field))) ** 2
    otf = np.fft.fft2(psf / psf.sum())
    k = np.fft.fftfreq(n, d=1.0 / q)
    otf = otf * np.sinc(0.9 * k)[None, :] * np.sinc(0.9 * k)[:, None]
    centre = n // 2
    half = WINDOW // 2
    out = []
    for x0, y0 in offsets_px:
        spec = otf * np.exp(-2j * np.pi * (k[None, :] * x0 + k[:, None] * y0))
        img = np.fft.fftshift(np.real(np.fft.ifft2(spec))) * q * q
        rows = centre + q * np.arange(-half, half + 1)
        out.append(flux * img[np.ix_(rows, rows)])
    return np.array(out)


def score(result, dx, dy, true):
    """(x, y) RMS px of the estimated offsets' errors, their largest pull, and the (x, y) RMS px
    of the commanded offsets' errors (the stage's `true` errors) to beat."""
    est = np.stack([result.offsets.dx_px - dx, result.offsets.dy_px - dy])
    sigma = np.stack([result.sigma_x_px, result.sigma_y_px])
    error = est - true
    commanded = np.sqrt(np.mean(true**2, axis=1))
    return np.sqrt(np.mean(error**2, axis=1)), np.abs(error / sigma).max(), commanded


@pytest.mark.parametrize("sigma_psf_px", [0.8, 1.2])
def test_gaussian_grid_offsets_recovered(sigma_psf_px):
    dx, dy = grid()
    true = stage_errors(1)
    imgs = np.array(
        [
            gaussian_image(a + ea, b + eb, sigma_psf_px)
            for a, b, ea, eb in zip(dx, dy, *true, strict=True)
        ]
    )
    result = register_grid_offsets(imgs, dx, dy, STAGE_PX)
    rms, pull, commanded = score(result, dx, dy, true)
    print(f"\nGaussian {sigma_psf_px}: estimate {rms} commanded {commanded} max pull {pull:.2f}")
    assert np.all(rms < 0.25 * commanded)
    assert pull < 4.0
    assert result.prior_stated and result.prior_sigma_px == STAGE_PX
    assert abs(np.mean(result.offsets.dx_px - dx)) < 1e-12


@pytest.fixture(scope="module", params=[1.0, 0.6])
def trefoil_bench(request):
    """Defocus 1.0 wave (a smooth ePSF) or 0.6 wave (Cao et al.'s sharp one) + trefoil."""
    dx, dy = grid()
    true = stage_errors(7)
    clean = diffraction_images(zip(dx + true[0], dy + true[1], strict=True), request.param)
    return request.param, dx, dy, true, clean


def test_trefoil_noisy_grid_within_uncertainty(trefoil_bench):
    """Shot noise of 4e5 e images averaged over 20 frames (gain 1, read noise 5 e): the random
    part (~0.0003 px) is well below the stage's 0.006 px. A smooth ePSF beats the commanded
    offsets; the sharp one (its 4 x 4 grid aliases) is no worse than them."""
    defocus, dx, dy, true, clean = trefoil_bench
    rng = np.random.default_rng(11)
    noisy = clean + rng.normal(0.0, 1.0, clean.shape) * np.sqrt((clean + 25.0) / 20.0)
    result = register_grid_offsets(noisy, dx, dy, STAGE_PX)
    rms, pull, commanded = score(result, dx, dy, true)
    print(
        f"\ntrefoil, defocus {defocus}, noise: estimate {rms} commanded {commanded} "
        f"max pull {pull:.2f} truncation {result.truncation_rms_px:.4f}"
    )
    assert pull < 4.0
    if defocus >= 1.0:
        assert np.mean(rms) < 0.8 * np.mean(commanded)
    else:
        assert np.all(rms < 1.1 * commanded)


def test_prior_decides_without_data_and_is_estimated_when_unstated(trefoil_bench):
    defocus, dx, dy, true, clean = trefoil_bench
    tight = register_grid_offsets(clean, dx, dy, 1e-7)
    np.testing.assert_allclose(tight.offsets.dx_px, dx, atol=1e-6)
    assert np.all(tight.sigma_x_px < 1e-7)
    unstated = register_grid_offsets(clean, dx, dy, None)
    assert not unstated.prior_stated and unstated.prior_sigma_px <= WIDE_PRIOR_PX
    rms, pull, commanded = score(unstated, dx, dy, true)
    print(
        f"\ntrefoil, defocus {defocus}, noise-free, prior not stated: estimate {rms} "
        f"prior {unstated.prior_sigma_px:.4f} px, max pull {pull:.2f}"
    )
    assert pull < 4.0
    assert np.mean(rms) < 1.1 * np.mean(commanded)
