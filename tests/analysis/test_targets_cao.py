"""Accuracy targets of the centroid algorithms against the simulator (Cao et al. 2019, sec. 3).

The paper's bench: a fixed 5 x 5 window on one pixel, the star at 21 x 21 positions over
[-0.5, 0.5] px (0.05 px steps), reference ePSF from the M = 4 grid with a 7 px window, flux and
background free, noise off, perfect stage. Systematic RMS = RMS of the error about its mean,
per axis. Run with ``-s`` to see the measured figures.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_backend.detector import Detector, DetectorSpec
from sim_backend.optics import OpticsSpec
from sim_backend.rng import frame_rng
from sim_backend.spot import PixelSpec, SpotRenderer
from station.analysis.centroid import NoiseModel
from station.analysis.centroiders import make_centroider
from station.analysis.cramer_rao import cramer_rao_position
from station.analysis.epsf import build_reference_epsf
from station.analysis.epsf_model import PupilOptics

X0 = Y0 = 100
CASES = {
    # name: (pitch_um, fill, F, zernike, cog target, resampling target, epsf_model target)
    "defocus": (10.0, 0.81, 1.2, {4: 0.6}, 0.040, 0.006, 0.002),
    "defocus+coma": (10.0, 0.81, 1.2, {4: 0.6, 8: 0.05}, 0.054, 0.008, 0.003),
    "other bench": (5.5, 0.6, 2.0, {4: 0.4, 6: 0.1, 11: 0.05}, None, None, 0.002),
}


def renderer(case):
    pitch, fill, f_number, zern = CASES[case][:4]
    optics = OpticsSpec(f_number, (600.0,), (1.0,), zern)
    return SpotRenderer(optics, PixelSpec(pitch, fill)), PupilOptics(f_number, pitch)


def reference_grid(rend, m=4):
    offs = -0.5 + np.arange(m) / m
    dx, dy = (a.ravel() for a in np.meshgrid(offs, offs))
    imgs = np.array(
        [
            rend.render(X0 + a, Y0 + b, (X0 - 3, Y0 - 3, 7, 7), 1e5)
            for a, b in zip(dx, dy, strict=True)
        ]
    )
    return imgs, dx, dy


@pytest.fixture(scope="module", params=list(CASES))
def bench(request):
    case = request.param
    rend, pupil = renderer(case)
    imgs, dx, dy = reference_grid(rend)
    ref = build_reference_epsf(imgs, dx, dy)
    t = np.linspace(-0.5, 0.5, 21)
    tx, ty = (a.ravel() for a in np.meshgrid(t, t))
    win = np.array(
        [
            rend.render(X0 + a, Y0 + b, (X0 - 2, Y0 - 2, 5, 5), 1e5)
            for a, b in zip(tx, ty, strict=True)
        ]
    )
    on_grid = np.isin(np.round(tx, 6), np.round(dx, 6)) & np.isin(np.round(ty, 6), np.round(dy, 6))
    results = {}
    for name in ("cog", "resampling", "epsf_model"):
        opts = {"optics": pupil} if name == "epsf_model" else {}
        res = make_centroider(name, ref, **opts)(win, X0 - 2, Y0 - 2)
        assert res.ok.all(), (case, name)
        ex, ey = res.x_px - (X0 + tx), res.y_px - (Y0 + ty)
        results[name] = (ex, ey)
    return case, results, on_grid


def sys_rms(ex, ey, keep=None):
    keep = np.ones(ex.shape, bool) if keep is None else keep
    return max(np.std(ex[keep]), np.std(ey[keep]))


def test_systematic_errors_meet_targets(bench):
    case, results, on_grid = bench
    cog_t, res_t, mod_t = CASES[case][4:]
    rms = {k: sys_rms(*v) for k, v in results.items()}
    # the model algorithm is also judged on the 425 positions that built nothing it uses
    off = sys_rms(*results["epsf_model"], keep=~on_grid)
    print(
        f"\n[{case}] systematic RMS px: "
        + ", ".join(f"{k} {v:.4f}" for k, v in rms.items())
        + f", epsf_model off-grid {off:.4f}"
    )
    if cog_t is not None:
        assert rms["cog"] == pytest.approx(cog_t, rel=0.10)  # the paper's CoG figure
    if res_t is not None:
        assert rms["resampling"] <= res_t
    else:
        assert rms["resampling"] < 0.25 * rms["cog"]
    assert rms["epsf_model"] < 0.1 * rms["cog"]
    assert rms["epsf_model"] <= mod_t and off <= mod_t


def test_resampling_random_error_near_cramer_rao_bound():
    """Single noisy frames, noise-weighted fit, SNR 50 / 150 / 500, 600 frames at each of two
    positions; the bound uses the simulator's own pixel model (finite differences)."""
    rend, _ = renderer("defocus")
    ref = build_reference_epsf(*reference_grid(rend))
    gain, read_e, bg_e = 4.0, 5.0, 20.0
    det = Detector(
        DetectorSpec(
            read_noise_e=read_e,
            gain_e_per_adu=gain,
            bias_adu=100,
            bit_depth=16,
            full_well_e=1e7,
            dark_current_e_per_s=0.0,
        ),
        256,
        256,
        seed=1,
    )
    read_eff = np.hypot(read_e, gain / np.sqrt(12))  # ADC rounding adds gain^2 / 12
    cen = make_centroider("resampling", ref, noise=NoiseModel(read_eff / gain, gain, 100.0))
    roi = (X0 - 2, Y0 - 2, 5, 5)
    n = 600
    tol = 4 / np.sqrt(2 * n)
    for snr in (50, 150, 500):
        c = 25 * (bg_e + read_eff**2)
        star_e = (snr**2 + np.sqrt(snr**4 + 4 * snr**2 * c)) / 2  # N / sqrt(N + c) = snr
        for k, (px, py) in enumerate(((0.13, -0.31), (-0.37, 0.21))):
            x, y = X0 + px, Y0 + py
            unit = rend.render(x, y, roi, 1.0)
            flux = star_e / unit.sum()
            frames = np.array(
                [
                    det.expose(
                        unit * flux, 0.0, roi, frame_rng(7, snr * 10 + k, f), background_e=bg_e
                    )
                    for f in range(n)
                ]
            ).astype(float)
            res = cen(frames, roi[0], roi[1])
            assert res.ok.mean() >= 0.98
            crb = cramer_rao_position(
                lambda a, b: rend.render(a, b, roi, 1.0), x, y, flux, bg_e, read_eff
            )
            # local slope of the estimator's systematic error (a biased estimator's bound
            # is |slope| * CRB), from noise-free frames 0.01 px apart
            d = 0.01
            clean = (
                np.array(
                    [
                        rend.render(x + s, y + t, roi, flux) + bg_e
                        for s, t in ((-d, 0), (d, 0), (0, -d), (0, d))
                    ]
                )
                / gain
                + 100
            )
            cr = cen(clean, roi[0], roi[1])
            slope_x = (cr.x_px[1] - cr.x_px[0]) / (2 * d)
            slope_y = (cr.y_px[3] - cr.y_px[2]) / (2 * d)
            for est, bound, slope, axis in (
                (res.x_px, crb.sigma_x_px, slope_x, "x"),
                (res.y_px, crb.sigma_y_px, slope_y, "y"),
            ):
                ratio = np.std(est[res.ok]) / bound
                print(f"SNR {snr} pos {k} {axis}: std/CRB {ratio:.3f} (slope {slope:.3f})")
                assert ratio <= 1.15
                assert ratio / abs(slope) >= 1 - tol  # cannot beat the (biased) bound
                # the reported standard error describes the actual scatter
                reported = np.median((res.sigma_x_px if axis == "x" else res.sigma_y_px)[res.ok])
                assert np.std(est[res.ok]) / reported == pytest.approx(1.0, abs=tol + 0.03)
