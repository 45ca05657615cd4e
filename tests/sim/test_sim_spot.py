"""Acceptance tests of the spot renderer against Cao et al. 2019 (SEEDS.md section A) and an
independent brute-force forward model written here (pupil FFT + spatial box integration)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import correlate1d

from sim_backend.optics import OpticsSpec, cutoff_cycles_per_px
from sim_backend.spot import PixelSpec, SpotRenderer

PITCH_UM = 10.0
F_NUMBER = 1.2
WAVELENGTH_NM = 600.0
DEFOCUS = {4: 0.6}
DEFOCUS_COMA = {4: 0.6, 8: 0.05}
OFFSETS_PX = np.round(np.arange(-10, 11) * 0.05, 12)  # 21 positions over [-0.5, 0.5]


def cao_renderer(zernike: dict[int, float], fill_factor: float = 0.81) -> SpotRenderer:
    optics = OpticsSpec(F_NUMBER, (WAVELENGTH_NM,), (1.0,), zernike)
    return SpotRenderer(optics, PixelSpec(PITCH_UM, fill_factor))


@pytest.fixture(scope="module")
def defocus_renderer() -> SpotRenderer:
    return cao_renderer(DEFOCUS)


@pytest.fixture(scope="module")
def coma_renderer() -> SpotRenderer:
    return cao_renderer(DEFOCUS_COMA)


def cog_errors(window_of) -> tuple[np.ndarray, np.ndarray]:
    """Plain CoG error (x, y) over the 21 x 21 offsets; window_of(dx, dy) -> 5 x 5 image whose
    centre pixel is at offset 0."""
    yy, xx = np.mgrid[-2:3, -2:3]
    ex = np.empty((21, 21))
    ey = np.empty((21, 21))
    for i, dy in enumerate(OFFSETS_PX):
        for j, dx in enumerate(OFFSETS_PX):
            im = window_of(dx, dy)
            ex[i, j] = (im * xx).sum() / im.sum() - dx
            ey[i, j] = (im * yy).sum() / im.sum() - dy
    return ex, ey


def renderer_cog_errors(renderer: SpotRenderer) -> tuple[np.ndarray, np.ndarray]:
    cx, cy = 700, 300  # a pixel centre; the 5 x 5 window is centred on it
    return cog_errors(lambda dx, dy: renderer.render(cx + dx, cy + dy, (cx - 2, cy - 2, 5, 5), 1e4))


# ----- independent forward model ----------------------------------------------------------
SAMPLES_PER_PX = 40
N_FFT = 1024


def brute_force_epsf(zernike: dict[int, float], side_px: float = 0.9) -> np.ndarray:
    """ePSF sampled every 1/40 px (index N_FFT//2 = star), unit energy: PSF = |FFT(pupil)|^2 of a
    point-sampled binary pupil, then the energy inside a side_px square summed (trapezoid)."""
    fc = cutoff_cycles_per_px(WAVELENGTH_NM, F_NUMBER, PITCH_UM)
    radius = 0.5 * N_FFT * fc / SAMPLES_PER_PX  # pupil radius in samples for a 1/40 px PSF grid
    i = (np.arange(N_FFT) - N_FFT // 2) / radius
    px, py = np.meshgrid(i, i)
    rho2 = px * px + py * py
    wave = zernike.get(4, 0.0) * np.sqrt(3.0) * (2.0 * rho2 - 1.0)
    wave += zernike.get(8, 0.0) * np.sqrt(8.0) * (3.0 * rho2 - 2.0) * px  # rho cos(theta) = px
    pupil = np.where(rho2 <= 1.0, np.exp(2j * np.pi * wave), 0.0)
    psf = np.abs(np.fft.fftshift(np.fft.fft2(np.fft.ifftshift(pupil)))) ** 2
    psf /= psf.sum()
    n_side = round(side_px * SAMPLES_PER_PX)
    assert n_side % 2 == 0 and abs(n_side - side_px * SAMPLES_PER_PX) < 1e-9
    weights = np.ones(n_side + 1)
    weights[[0, -1]] = 0.5
    epsf = correlate1d(psf, weights, axis=0, mode="wrap")
    return correlate1d(epsf, weights, axis=1, mode="wrap")


def brute_force_window(epsf: np.ndarray, dx: float, dy: float, size: int = 5) -> np.ndarray:
    """size x size pixel values, centre pixel at offset 0, star at (dx, dy)."""
    steps = np.arange(size) - size // 2
    c = N_FFT // 2
    rows = c + np.round((steps - dy) * SAMPLES_PER_PX).astype(int)
    cols = c + np.round((steps - dx) * SAMPLES_PER_PX).astype(int)
    return epsf[np.ix_(rows, cols)]


@pytest.fixture(scope="module")
def brute_defocus() -> np.ndarray:
    return brute_force_epsf(DEFOCUS)


@pytest.fixture(scope="module")
def brute_coma() -> np.ndarray:
    return brute_force_epsf(DEFOCUS_COMA)


# ----- Cao et al. figures ----------------------------------------------------------------
def test_cutoff_is_13_89_cycles_per_px():
    assert cutoff_cycles_per_px(600.0, 1.2, 10.0) == pytest.approx(13.889, abs=1e-3)


def test_ee_radius_of_cao_psf(defocus_renderer):
    radius = defocus_renderer.optical_psf_ee_radius_px(0.6827)
    print(f"68.27 % EE radius: {radius:.4f} px")
    assert radius == pytest.approx(0.45, abs=0.02)


def test_ee_radius_matches_brute_force_psf(defocus_renderer):
    """EE radius by direct summation of the brute-force PSF samples (sub-sample discs)."""
    fc = cutoff_cycles_per_px(WAVELENGTH_NM, F_NUMBER, PITCH_UM)
    radius = 0.5 * N_FFT * fc / SAMPLES_PER_PX
    i = (np.arange(N_FFT) - N_FFT // 2) / radius
    px, py = np.meshgrid(i, i)
    rho2 = px * px + py * py
    pupil = np.where(rho2 <= 1, np.exp(2j * np.pi * 0.6 * np.sqrt(3) * (2 * rho2 - 1)), 0)
    psf = np.abs(np.fft.fftshift(np.fft.fft2(np.fft.ifftshift(pupil)))) ** 2
    psf /= psf.sum()
    u = (np.arange(N_FFT) - N_FFT // 2) / SAMPLES_PER_PX
    r = np.hypot(*np.meshgrid(u, u)).ravel()
    order = np.argsort(r)
    energy = np.cumsum(psf.ravel()[order])
    r_brute = r[order][np.searchsorted(energy, 0.6827)]
    assert defocus_renderer.optical_psf_ee_radius_px(0.6827) == pytest.approx(r_brute, abs=0.01)


def test_cog_s_curve_rms_defocus(defocus_renderer):
    ex, ey = renderer_cog_errors(defocus_renderer)
    print(f"CoG RMS defocus: x {ex.std():.4f} px, y {ey.std():.4f} px")
    assert 0.036 <= ex.std() <= 0.044
    assert ey.std() == pytest.approx(ex.std(), rel=1e-6)  # rotationally symmetric PSF


def test_cog_s_curve_rms_defocus_and_coma(coma_renderer):
    ex, _ = renderer_cog_errors(coma_renderer)
    print(f"CoG RMS defocus + x-coma: x {ex.std():.4f} px")
    assert 0.047 <= ex.std() <= 0.057


@pytest.mark.parametrize("zernike", [DEFOCUS, DEFOCUS_COMA], ids=["defocus", "defocus+coma"])
def test_independent_model_reproduces_cog_rms(zernike, request):
    renderer = request.getfixturevalue("defocus_renderer" if 8 not in zernike else "coma_renderer")
    epsf = request.getfixturevalue("brute_defocus" if 8 not in zernike else "brute_coma")
    ex_r, ey_r = renderer_cog_errors(renderer)
    ex_b, ey_b = cog_errors(lambda dx, dy: brute_force_window(epsf, dx, dy))
    print(f"CoG RMS x renderer {ex_r.std():.5f} vs brute force {ex_b.std():.5f}")
    assert ex_r.std() == pytest.approx(ex_b.std(), rel=0.03)
    assert ey_r.std() == pytest.approx(ey_b.std(), rel=0.03)
    # the S-curves themselves agree, not only their RMS
    assert np.abs(ex_r - ex_b).max() < 0.1 * ex_b.std()


def test_independent_model_pixel_values(defocus_renderer, brute_defocus):
    for dx, dy in [(0.0, 0.0), (0.2, -0.35), (-0.45, 0.1)]:
        im = defocus_renderer.render(40 + dx, 50 + dy, (37, 47, 7, 7), 1.0)
        ref = brute_force_window(brute_defocus, dx, dy, size=7)
        assert np.abs(im - ref).max() < 5e-3 * ref.max()


# ----- exactness -------------------------------------------------------------------------
def test_flux_is_conserved_with_fill_factor_one():
    renderer = cao_renderer(DEFOCUS, fill_factor=1.0)
    for x, y in [(100.0, 200.0), (100.37, 200.81)]:
        im = renderer.render(x, y, (round(x) - 20, round(y) - 20, 41, 41), 5000.0)
        assert im.sum() == pytest.approx(5000.0, rel=1e-3)


def test_fill_factor_loses_the_inactive_fraction(defocus_renderer):
    sums = [
        defocus_renderer.render(100 + dx, 200 + dy, (84, 184, 32, 32), 1.0).sum()
        for dx in OFFSETS_PX[::4]
        for dy in OFFSETS_PX[::4]
    ]
    assert np.mean(sums) == pytest.approx(0.81, rel=1e-3)


@pytest.mark.parametrize("x, y", [(30.0, 40.0), (30.27, 40.61), (30.5, 39.93)])
def test_shift_by_one_pixel_is_exact(coma_renderer, x, y):
    roi = (25, 35, 11, 11)
    base = coma_renderer.render(x, y, roi, 1.0)
    moved_x = coma_renderer.render(x + 1, y, (26, 35, 11, 11), 1.0)
    moved_y = coma_renderer.render(x, y + 1, (25, 36, 11, 11), 1.0)
    assert np.abs(moved_x - base).max() <= 1e-6 * base.max()
    assert np.abs(moved_y - base).max() <= 1e-6 * base.max()


def mean_cog_error(renderer: SpotRenderer, grid_x: np.ndarray, grid_y: np.ndarray):
    """First moment about the star over total energy, summed over uniform sub-pixel positions
    (the S-curve averages out), window 41 x 41 holding the whole render box."""
    yy, xx = np.mgrid[0:41, 0:41]
    moment_x = moment_y = energy = 0.0
    for dx in grid_x:
        for dy in grid_y:
            im = renderer.render(20 + dx, 20 + dy, (0, 0, 41, 41), 1.0)
            moment_x += (im * (xx - 20 - dx)).sum()
            moment_y += (im * (yy - 20 - dy)).sum()
            energy += im.sum()
    return moment_x / energy, moment_y / energy


def test_subpixel_placement_moves_the_true_centroid_exactly(coma_renderer):
    """The spot's mean centroid over a uniform 10 x 10 sub-pixel grid (the S-curve averages out)
    is the true centroid offset, whatever the base position: placement far below 1e-3 px."""
    true_dx, true_dy = coma_renderer.spot_centroid_offset_px()
    g_tilt_px = 2 * F_NUMBER * WAVELENGTH_NM * 1e-3 * 0.05 * np.sqrt(8) / PITCH_UM
    assert true_dx == pytest.approx(g_tilt_px, rel=0.01)  # mean wavefront slope of x-coma
    assert abs(true_dy) < 1e-9
    grid = np.arange(10) / 10
    for base in (0.0, 0.0137, -0.3311):
        mean_dx, mean_dy = mean_cog_error(coma_renderer, grid + base, grid)
        # the render box (pixels within period_px / 2 of the star) jumps by one pixel as the star
        # crosses a pixel; its edge pixels (1e-6 of the flux, 16 px lever arm) give ~5e-5 px
        assert mean_dx == pytest.approx(true_dx, abs=1e-4)
        assert mean_dy == pytest.approx(true_dy, abs=1e-4)


def test_window_far_from_star_is_dark(defocus_renderer):
    assert not defocus_renderer.render(100.0, 100.0, (200, 200, 7, 7), 1e4).any()


def test_large_window_holds_the_spot_and_zero_far_away(defocus_renderer):
    im = defocus_renderer.render(100.2, 100.7, (60, 60, 81, 81), 1.0)
    small = defocus_renderer.render(100.2, 100.7, (95, 95, 11, 11), 1.0)
    # bit-exact: both windows are cut from one period-box render (one machine): exact
    assert np.array_equal(im[35:46, 35:46], small)
    assert not im[:, :20].any() and not im[:20, :].any()


# ----- optical state ---------------------------------------------------------------------
def test_diffraction_limited_mtf_matches_the_analytic_formula():
    renderer = cao_renderer({})
    transfer = renderer.optical_transfer()
    k = transfer.k_max
    fc = cutoff_cycles_per_px(WAVELENGTH_NM, F_NUMBER, PITCH_UM)
    f = np.arange(0, k + 1) / transfer.period_px
    nu = np.clip(f / fc, 0, 1)
    analytic = 2 / np.pi * (np.arccos(nu) - nu * np.sqrt(1 - nu * nu))
    mtf = np.abs(transfer.otf[k, k:])
    assert np.abs(mtf - analytic).max() < 5e-3
    assert not mtf[f > fc + 2 / transfer.period_px].any()  # nothing beyond the cut-off


def test_central_obscuration_otf_at_high_frequency():
    """For shifts s > 1 + eps (radius units) the two shifted annuli overlap outside both holes,
    so the normalised OTF is the clear one divided by the annulus area fraction 1 - eps^2."""
    eps = 0.3
    clear = cao_renderer({}).optical_transfer()
    annulus = SpotRenderer(
        OpticsSpec(F_NUMBER, (WAVELENGTH_NM,), (1.0,), {}, obscuration=eps), PixelSpec(PITCH_UM)
    ).optical_transfer()
    k = clear.k_max
    nu = np.arange(0, k + 1) / clear.period_px / cutoff_cycles_per_px(600.0, 1.2, 10.0)
    band = (nu > (1 + eps) / 2 + 0.02) & (nu < 0.97)
    ratio = annulus.otf[k, k:][band].real / clear.otf[k, k:][band].real
    assert np.allclose(ratio, 1 / (1 - eps**2), rtol=2e-3)
    low = (nu > 0.1) & (nu < 0.4)  # the hole takes contrast from the middle frequencies
    assert (annulus.otf[k, k:][low].real < clear.otf[k, k:][low].real).all()


def test_bad_star_position_is_rejected(defocus_renderer):
    with pytest.raises(ValueError, match="behind the sensor"):
        defocus_renderer.render(float("nan"), 3.0, (0, 0, 5, 5), 1.0)


def test_band_is_weighted_sum_of_wavelengths():
    band = OpticsSpec(1.2, (500.0, 700.0), (3.0, 1.0), DEFOCUS)
    pixel = PixelSpec(PITCH_UM, 0.81)
    roi = (8, 8, 5, 5)
    img_band = SpotRenderer(band, pixel).render(10.3, 9.8, roi, 1.0)
    parts = [
        SpotRenderer(OpticsSpec(1.2, (w,), (1.0,), DEFOCUS), pixel).render(10.3, 9.8, roi, 1.0)
        for w in (500.0, 700.0)
    ]
    assert np.allclose(img_band, 0.75 * parts[0] + 0.25 * parts[1], rtol=0, atol=1e-12)


def test_defocus_mm_adds_noll_4():
    optics = OpticsSpec(F_NUMBER, (WAVELENGTH_NM,), (1.0,), {4: 0.2})
    pixel = PixelSpec(PITCH_UM, 0.81)
    moved = SpotRenderer(optics, pixel, defocus_waves_per_mm=8.0).render(
        5.1, 5.2, (2, 2, 7, 7), 1.0, defocus_mm=0.05
    )
    assert np.allclose(moved, cao_renderer(DEFOCUS).render(5.1, 5.2, (2, 2, 7, 7), 1.0), atol=1e-12)


def test_field_terms_scale_with_field_squared():
    optics = OpticsSpec(
        F_NUMBER, (WAVELENGTH_NM,), (1.0,), {4: 0.1}, field_zernike_waves_rms={4: 1.0}
    )
    renderer = SpotRenderer(optics, PixelSpec(PITCH_UM, 0.81), field_step=0.1)
    at_field = renderer.render(5.4, 5.2, (2, 2, 7, 7), 1.0, field=(0.3, -0.4))  # h^2 = 0.25
    centre = cao_renderer({4: 0.35}).render(5.4, 5.2, (2, 2, 7, 7), 1.0)
    assert np.allclose(at_field, centre, atol=1e-12)
    assert not np.allclose(renderer.render(5.4, 5.2, (2, 2, 7, 7), 1.0), centre, atol=1e-4)


def test_response_map_of_a_square_equals_the_fill_factor():
    rmap = np.zeros((10, 10))
    rmap[1:9, 1:9] = 1.0  # centred 0.8 px square
    optics = OpticsSpec(F_NUMBER, (WAVELENGTH_NM,), (1.0,), DEFOCUS)
    by_map = SpotRenderer(optics, PixelSpec(PITCH_UM, response_map=rmap))
    by_fill = SpotRenderer(optics, PixelSpec(PITCH_UM, fill_factor=0.64))
    roi = (0, 0, 9, 9)
    from_map = by_map.render(4.3, 3.9, roi, 1.0)
    assert np.allclose(from_map, by_fill.render(4.3, 3.9, roi, 1.0), rtol=0, atol=1e-12)


def test_asymmetric_response_map_shifts_the_spot_centroid():
    rmap = np.ones((4, 4))
    rmap[:, 2:] = 3.0  # right half 3x as sensitive: response centroid at +0.125 px
    optics = OpticsSpec(F_NUMBER, (WAVELENGTH_NM,), (1.0,), DEFOCUS)
    renderer = SpotRenderer(optics, PixelSpec(PITCH_UM, response_map=rmap))
    dx, dy = renderer.spot_centroid_offset_px()
    assert dx == pytest.approx(-0.125, abs=1e-5) and abs(dy) < 1e-5
    mean_dx, mean_dy = mean_cog_error(renderer, np.arange(8) / 8, np.arange(8) / 8)
    assert mean_dx == pytest.approx(dx, abs=1e-4) and abs(mean_dy) < 1e-4
