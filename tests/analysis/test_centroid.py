"""Centroid algorithms on an analytic truth (pixel-integrated Gaussian, erf differences): batch
interface, accuracy, standard errors, flags and typed errors, sine compensation, CRB."""

from __future__ import annotations

import analytic_star
import numpy as np
import pytest

from sim_backend.spot import grid_offsets_px
from station.analysis.centroid import NoiseModel, SineCompensation, fit_sine_compensation
from station.analysis.centroiders import ALGORITHMS, make_centroider
from station.analysis.cramer_rao import cramer_rao_position, epsf_pixel_model
from station.analysis.epsf import build_reference_epsf
from station.errors import AnalysisError, SaturatedFrame, StarNotFound

SIGMA = 0.55


def gauss_pixels(x, y, col0, row0, h, w, sigma=SIGMA, flux=1.0):
    return analytic_star.gauss_pixels(x, y, col0, row0, h, w, sigma, flux)


def gauss_reference(steps_per_pixel: int = 4, flux: float = 1.0, **options):
    """The reference ePSF of the Gaussian star (`flux`, 7 x 7 windows) on an M x M grid;
    `options` go to `build_reference_epsf`."""
    dx, dy = grid_offsets_px(steps_per_pixel)
    imgs = np.array([gauss_pixels(3 + a, 3 + b, 0, 0, 7, 7) for a, b in zip(dx, dy, strict=True)])
    return build_reference_epsf(imgs * flux, dx, dy, **options)


@pytest.fixture(scope="module")
def reference():
    return gauss_reference()


def star_batch(n, seed=0, flux=2e4, bg=100.0, size=5, spread=0.5, sigma=SIGMA):
    """Stars at random sub-pixel positions in windows at random sensor places."""
    rng = np.random.default_rng(seed)
    col0 = rng.integers(10, 1000, n).astype(float)
    row0 = rng.integers(10, 1000, n).astype(float)
    x = col0 + (size - 1) / 2 + rng.uniform(-spread, spread, n)
    y = row0 + (size - 1) / 2 + rng.uniform(-spread, spread, n)
    win = np.array(
        [
            gauss_pixels(a, b, c, r, size, size, sigma, flux) + bg
            for a, b, c, r in zip(x, y, col0, row0, strict=True)
        ]
    )
    return win, col0, row0, x, y


def test_registry_lists_and_builds_everything(reference):
    assert {"cog", "cog_threshold", "cog_sine", "gauss", "resampling", "epsf_model"} <= set(
        ALGORITHMS
    )
    with pytest.raises(AnalysisError, match="unknown centroid algorithm"):
        make_centroider("nope")
    with pytest.raises(AnalysisError, match="needs a reference"):
        make_centroider("resampling")
    with pytest.raises(AnalysisError, match="compensation"):
        make_centroider("cog_sine")


def test_model_fits_are_exact_on_noise_free_gaussians(reference):
    win, c0, r0, x, y = star_batch(200)
    for name, tol in (("gauss", 1e-6), ("resampling", 1e-5)):
        res = make_centroider(name, reference)(win, c0, r0)
        assert res.ok.all(), name
        assert np.abs(res.x_px - x).max() < tol, name
        assert np.abs(res.y_px - y).max() < tol, name
        np.testing.assert_allclose(res.background, 100.0, atol=1e-3)
        assert np.median(res.flux) == pytest.approx(2e4, rel=0.02)


def test_cog_family_biases_and_background(reference):
    win, c0, r0, x, y = star_batch(300, bg=0.0, sigma=0.3)
    plain = make_centroider("cog")(win, c0, r0)
    err = plain.x_px - x
    assert 1e-3 < np.std(err) < 0.05  # the S-curve of a sampled spot
    thr = make_centroider("cog_threshold", threshold_sigma=0.0)(win + 50.0, c0, r0)
    np.testing.assert_allclose(thr.background, 50.0, atol=0.1)

    # a background pulls the plain CoG towards the window centre (by bg * 25 / total = 6 %);
    # the background-subtracted one follows the background-free CoG
    def pull(res):
        return np.polyfit(x - (c0 + 2), res.x_px - x, 1)[0]

    biased = make_centroider("cog")(win + 50.0, c0, r0)
    assert pull(biased) - pull(plain) == pytest.approx(-50 * 25 / (2e4 + 50 * 25), abs=0.01)
    assert abs(pull(thr) - pull(plain)) < 0.002
    clip = make_centroider("cog_threshold", background="sigma_clip")(win + 50.0, c0, r0)
    assert np.std(clip.x_px - x) < 0.1


def test_sine_compensation_fit_and_inversion():
    t = np.linspace(-0.5, 0.5, 41)
    truth = SineCompensation((0.03, -0.004), (0.002, 0.0))
    measured = t + truth.bias_px(t)
    fitted = fit_sine_compensation(t, measured, harmonics=2)
    np.testing.assert_allclose(fitted.a, truth.a, atol=1e-12)
    np.testing.assert_allclose(fitted.b, truth.b, atol=1e-12)
    np.testing.assert_allclose(fitted.correct(measured + 7.0), t + 7.0, atol=1e-7)
    with pytest.raises(AnalysisError):
        fit_sine_compensation(t[:2], measured[:2])


def test_cog_sine_removes_fitted_s_curve():
    win, c0, r0, x, y = star_batch(400, bg=0.0, seed=1, sigma=0.3)
    cal_w, cal_c, cal_r, cal_x, cal_y = star_batch(400, bg=0.0, seed=2, sigma=0.3)
    base = make_centroider("cog_threshold", threshold_sigma=0.0)(cal_w, cal_c, cal_r)
    cx = fit_sine_compensation(cal_x, base.x_px, harmonics=2)
    cy = fit_sine_compensation(cal_y, base.y_px, harmonics=2)
    raw = make_centroider("cog_threshold", threshold_sigma=0.0)(win, c0, r0)
    comp = make_centroider("cog_sine", compensation_x=cx, compensation_y=cy, threshold_sigma=0.0)(
        win, c0, r0
    )
    assert np.std(comp.x_px - x) < 0.2 * np.std(raw.x_px - x)


@pytest.mark.parametrize(
    ("name", "options"),
    [("gauss", {}), ("resampling", {}), ("cog_threshold", {"threshold_sigma": 0})],
)
def test_standard_errors_match_scatter(name, options, reference):
    """Reported sigma vs the scatter over 600 noisy frames of one star (4-sigma bounds)."""
    gain, read, bias = 2.0, 3.0, 100.0
    noise = NoiseModel(np.sqrt(read**2 + 1 / 12), gain, bias)
    rng = np.random.default_rng(5)
    n = 600
    mean_e = gauss_pixels(50.2, 60.7, 48, 58, 5, 5, flux=8000) + 20.0
    frames = (rng.poisson(mean_e, (n, 5, 5)) + rng.normal(0, read * gain, (n, 5, 5))) / gain
    frames = np.rint(frames + bias)
    res = make_centroider(name, reference, noise=noise, **options)(frames, 48, 58)
    assert res.ok.mean() > 0.99
    tol = 4 * np.sqrt(1 / (2 * n))  # relative error of a standard deviation
    for est, sig in ((res.x_px, res.sigma_x_px), (res.y_px, res.sigma_y_px)):
        assert np.std(est) / np.median(sig) == pytest.approx(1.0, abs=tol + 0.03)


def test_resampling_reaches_cramer_rao_bound_on_gaussian(reference):
    read_e = 5.0
    noise = NoiseModel(read_e, 1.0, 0.0)
    rng = np.random.default_rng(9)
    n = 1500
    x, y, flux, bg = 20.1, 30.35, 3000.0, 10.0
    mean_e = gauss_pixels(x, y, 18, 28, 5, 5, flux=flux) + bg
    frames = rng.poisson(mean_e, (n, 5, 5)) + rng.normal(0, read_e, (n, 5, 5))
    res = make_centroider("resampling", reference, noise=noise)(frames, 18, 28)
    crb = cramer_rao_position(lambda a, b: gauss_pixels(a, b, 18, 28, 5, 5), x, y, flux, bg, read_e)
    tol = 4 * np.sqrt(1 / (2 * n))
    assert np.std(res.x_px) / crb.sigma_x_px == pytest.approx(1.0, abs=tol + 0.02)
    assert np.std(res.y_px) / crb.sigma_y_px == pytest.approx(1.0, abs=tol + 0.02)
    # the bound from the reference ePSF (analytic derivatives) agrees with the finite-difference one
    model = epsf_pixel_model(reference, 18, 28, 5, 5)
    crb_ref = cramer_rao_position(model, x, y, flux, bg, read_e)
    assert crb_ref.sigma_x_px == pytest.approx(crb.sigma_x_px, rel=1e-3)
    # nuisance parameters cost information
    fixed = cramer_rao_position(
        lambda a, b: gauss_pixels(a, b, 18, 28, 5, 5),
        x,
        y,
        flux,
        bg,
        read_e,
        free_flux_background=False,
    )
    assert fixed.sigma_x_px < crb.sigma_x_px


def test_flags_and_typed_errors(reference):
    win, c0, r0, _, _ = star_batch(3)
    win[1] = 100.0  # empty window
    edge = gauss_pixels(c0[2] + 4.3, r0[2] + 2, c0[2], r0[2], 5, 5, flux=2e4) + 100.0
    win[2] = edge
    for name in ("cog_threshold", "gauss", "resampling"):
        res = make_centroider(name, reference)(win, c0, r0)
        assert res.ok.tolist() == [True, False, False], name
    with pytest.raises(StarNotFound, match="window 1"):
        make_centroider("resampling", reference)(win, c0, r0, strict=True)
    with pytest.raises(SaturatedFrame, match="window 0"):
        make_centroider("gauss")(win[:1], c0[:1], r0[:1], saturation_adu=1000.0, strict=True)
    res = make_centroider("gauss")(win[:1], c0[:1], r0[:1], saturation_adu=1000.0)
    assert not res.ok[0]


def test_single_window_and_scalar_offsets(reference):
    win, c0, r0, x, y = star_batch(4)
    batch = make_centroider("resampling", reference)(win, c0, r0)
    one = make_centroider("resampling", reference)(win[2], c0[2], r0[2])
    assert one.x_px.shape == (1,)
    assert one.x_px[0] == pytest.approx(batch.x_px[2], abs=1e-9)


@pytest.mark.parametrize("half_width, grid", [(None, 4), (3.0, 4), (2.5, 4), (4.0, 16)])
@pytest.mark.parametrize("weighted", [False, True])
def test_one_window_path_matches_the_batch(half_width, grid, weighted):
    """Up to SMALL_BATCH windows are fitted one at a time (scalar fast path) and one window's
    flags are set in Python floats: results and flags equal those of a larger batch (also on a
    16x table with the Lanczos-4 kernel, as `epsf_model` tabulates it)."""
    ref = gauss_reference(grid, 1e4, half_width=half_width)
    win, c0, r0, _, _ = star_batch(12, seed=3)
    win[1] = 100.0  # empty window
    win[2] = gauss_pixels(c0[2] + 4.3, r0[2] + 2, c0[2], r0[2], 5, 5, flux=2e4) + 100.0
    noise = NoiseModel(4.0, 1.0, 100.0) if weighted else None
    cen = make_centroider("resampling", ref, noise=noise)
    batch = cen(win, c0, r0)
    assert batch.ok.tolist() == [True, False, False] + [True] * 9
    for k in range(len(win)):
        one = cen(win[k], c0[k], r0[k])
        assert one.ok[0] == batch.ok[k], k
        if not batch.ok[k]:
            continue  # a flagged window's numbers are ill-conditioned (flux ~ 0)
        for field in ("x_px", "y_px", "sigma_x_px", "sigma_y_px", "flux", "background"):
            a, b = getattr(one, field)[0], getattr(batch, field)[k]
            assert a == pytest.approx(b, rel=1e-9, abs=1e-9, nan_ok=True), (k, field)


@pytest.mark.parametrize("half_width, grid", [(None, 4), (4.0, 16)])
@pytest.mark.parametrize("weighted", [False, True])
def test_all_zero_window_is_flagged_one_at_a_time_as_in_a_batch(half_width, grid, weighted):
    """A window of zeros (dark-subtracted, no star) fits to exactly zero flux: one window at a
    time it is flagged with non-finite sigmas, as in a batch (it used to raise
    ZeroDivisionError)."""
    ref = gauss_reference(grid, 1e4, half_width=half_width)
    cen = make_centroider("resampling", ref, noise=NoiseModel(4.0, 1.0) if weighted else None)
    win, c0, r0, _, _ = star_batch(6, seed=5, bg=0.0)
    win[0] = 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        batch = cen(win, c0, r0)
    one = cen(win[0], c0[0], r0[0])
    assert batch.ok.tolist() == [False] + [True] * 5
    assert not one.ok[0]
    assert one.flux[0] == batch.flux[0] == 0.0
    assert not np.isfinite(one.sigma_x_px[0]) and not np.isfinite(batch.sigma_x_px[0])
