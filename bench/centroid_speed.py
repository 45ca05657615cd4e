"""Centroid speed and accuracy on one core: every algorithm, batch of 10,000 and one star at a
time, against photutils' PSF fitting (PSFPhotometry + ImagePSF from the same reference).

Stars: the paper's optics (10 um pixels, fill 0.81, 600 nm, F/1.2, defocus 0.6 wave RMS) from the
simulator, 5 x 5 windows at random sub-pixel positions, shot + read noise at SNR ~100 (200
distinct positions, independent noise per star), dark-subtracted as the S-curve procedure does.
Errors are RMS over both axes against truth.
Times are medians of several repeats, wall clock (perf_counter) and, beside it, the process's CPU
time (process_time), which a shared, loaded machine inflates less. The S-curve line times the
centroiding of a grid-scan S-curve analysis (231 positions x 20 frames = 4,620 windows, the six
algorithms, noise-weighted as the procedure runs them), not the reference build.

    .venv/bin/python bench/centroid_speed.py [--quick]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from sim_backend.detector import Detector, DetectorSpec  # noqa: E402
from sim_backend.optics import OpticsSpec  # noqa: E402
from sim_backend.rng import frame_rng  # noqa: E402
from sim_backend.spot import PixelSpec, SpotRenderer, grid_images  # noqa: E402
from station.analysis.centroid import NoiseModel, fit_sine_compensation  # noqa: E402
from station.analysis.centroiders import make_centroider  # noqa: E402
from station.analysis.epsf import build_reference_epsf  # noqa: E402
from station.analysis.epsf_model import PupilOptics  # noqa: E402

X0 = Y0 = 100
GAIN, READ_E, BG_E, BIAS = 1.0, 5.0, 20.0, 100.0


def make_stars(rend, n, n_pos, snr, seed):
    """Dark-subtracted windows [n, 5, 5] ADU (bias removed), col0, row0 and true (x, y); flux
    set for the wanted SNR."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.5, 0.5, (n_pos, 2))
    roi = (X0 - 2, Y0 - 2, 5, 5)
    c = 25 * (BG_E + READ_E**2)
    star_e = (snr**2 + np.sqrt(snr**4 + 4 * snr**2 * c)) / 2
    units = [rend.render(X0 + p[0], Y0 + p[1], roi, 1.0) for p in pos]
    det = Detector(
        DetectorSpec(
            read_noise_e=READ_E,
            gain_e_per_adu=GAIN,
            bias_adu=BIAS,
            bit_depth=16,
            full_well_e=1e7,
            dark_current_e_per_s=0.0,
        ),
        256,
        256,
        seed=seed,
    )
    idx = np.arange(n) % n_pos
    win = np.array(
        [
            det.expose(
                units[i] * star_e / units[i].sum(),
                0.0,
                roi,
                frame_rng(seed, 0, k),
                background_e=BG_E,
            )
            for k, i in enumerate(idx)
        ]
    ).astype(float)
    # dark-subtracted, as the S-curve procedure hands them to every algorithm
    return win - BIAS, X0 + pos[idx, 0], Y0 + pos[idx, 1]


def timed(fn):
    """(wall s, CPU s, result) of one call."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w0, time.process_time() - c0, out


def time_batch(cen, win, repeats):
    """Median wall and CPU seconds per star over ``repeats`` batch calls, and the result."""
    runs = [timed(lambda: cen(win, X0 - 2, Y0 - 2)) for _ in range(repeats)]
    wall, cpu = (float(np.median([r[i] for r in runs])) / len(win) for i in (0, 1))
    return wall, cpu, runs[-1][2]


def time_single(cen, win, n_single):
    """Median wall and CPU seconds of a one-window call."""
    runs = [timed(lambda k=k: cen(win[k], X0 - 2, Y0 - 2)) for k in range(n_single)]
    return tuple(float(np.median([r[i] for r in runs])) for i in (0, 1))


def time_scurve(algorithms, win, repeats):
    """Median wall and CPU seconds to centroid ``win`` with every algorithm in turn."""
    runs = [
        timed(lambda: [cen(win, X0 - 2, Y0 - 2) for cen in algorithms.values()])
        for _ in range(repeats)
    ]
    return tuple(float(np.median([r[i] for r in runs])) for i in (0, 1))


def rms_err(x, y, tx, ty):
    return float(np.sqrt(0.5 * np.mean((x - tx) ** 2 + (y - ty) ** 2)))


def photutils_peer(ref, win, tx, ty, noise):
    """PSFPhotometry on a mosaic of the windows, background given, weighted by the noise."""
    from astropy.table import Table
    from photutils.psf import ImagePSF, PSFPhotometry

    n = len(win)
    side = int(np.ceil(np.sqrt(n)))
    tile = 9  # each 5 x 5 window in the middle of a 9 x 9 tile; the ring is masked
    mosaic = np.zeros((tile * side, tile * side))
    err = np.ones_like(mosaic)
    mask = np.ones_like(mosaic, dtype=bool)
    bg_adu = BG_E / GAIN  # the windows are dark-subtracted
    col_off = np.empty(n)
    row_off = np.empty(n)
    for k in range(n):
        r, c = divmod(k, side)
        sl = (slice(tile * r + 2, tile * r + 7), slice(tile * c + 2, tile * c + 7))
        mosaic[sl] = win[k] - bg_adu
        err[sl] = np.sqrt(noise.variance_adu2(win[k]))
        mask[sl] = False
        col_off[k], row_off[k] = tile * c + 2 - (X0 - 2), tile * r + 2 - (Y0 - 2)
    origin = (-ref.origin_x_px * ref.oversampling, -ref.origin_y_px * ref.oversampling)
    psf = ImagePSF(ref.samples, oversampling=ref.oversampling, origin=origin)
    cog = make_centroider("cog_threshold")(win, X0 - 2, Y0 - 2)
    init = Table(
        {
            "x": cog.x_px - ref.centroid_x_px + col_off,
            "y": cog.y_px - ref.centroid_y_px + row_off,
            "flux": win.sum(axis=(1, 2)) - 25 * bg_adu,
        }
    )
    # a 7 x 7 cutout holds the whole 5 x 5 window wherever the initial guess rounds to
    phot = PSFPhotometry(psf, fit_shape=(7, 7), aperture_radius=2.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        wall, cpu, tab = timed(lambda: phot(mosaic, mask=mask, error=err, init_params=init))
    x = np.asarray(tab["x_fit"]) - col_off + ref.centroid_x_px
    y = np.asarray(tab["y_fit"]) - row_off + ref.centroid_y_px
    return wall / n, cpu / n, rms_err(x, y, tx, ty)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2,000 stars, fewer repeats")
    args = ap.parse_args()
    n = 2000 if args.quick else 10000
    repeats = 2 if args.quick else 3
    n_single = 50 if args.quick else 200
    n_peer = 100 if args.quick else 200

    rend = SpotRenderer(OpticsSpec(1.2, (600.0,), (1.0,), {4: 0.6}), PixelSpec(10.0, 0.81))
    imgs, dx, dy = grid_images(rend, X0, Y0, (X0 - 3, Y0 - 3, 7, 7), 1e5)
    ref = build_reference_epsf(imgs, dx, dy)
    noise = NoiseModel(READ_E / GAIN, GAIN)  # dark-subtracted frames: bias 0
    win, tx, ty = make_stars(rend, n, 200, snr=100.0, seed=11)

    # sine compensation fitted on a separate, noise-free S-curve
    t = np.linspace(-0.5, 0.5, 41)
    cal = np.array([rend.render(X0 + a, Y0, (X0 - 2, Y0 - 2, 5, 5), 1e4) for a in t])
    base = make_centroider("cog_threshold")(cal, X0 - 2, Y0 - 2)
    comp = fit_sine_compensation(t, base.x_px - X0, harmonics=2)

    algorithms = {
        "cog": make_centroider("cog"),
        "cog_threshold": make_centroider("cog_threshold"),
        "cog_sine": make_centroider("cog_sine", compensation_x=comp, compensation_y=comp),
        "gauss": make_centroider("gauss", noise=noise),
        "resampling": make_centroider("resampling", ref),
        "resampling (weighted)": make_centroider("resampling", ref, noise=noise),
        "epsf_model": make_centroider("epsf_model", ref, optics=PupilOptics(1.2, 10.0)),
        "epsf_model (weighted)": make_centroider(
            "epsf_model", ref, noise=noise, optics=PupilOptics(1.2, 10.0)
        ),
    }
    rows = {}
    for name, cen in algorithms.items():
        per_star, per_star_cpu, res = time_batch(cen, win, repeats)
        single, single_cpu = time_single(cen, win, n_single)
        rows[name] = {
            "batch_us": per_star * 1e6,
            "batch_cpu_us": per_star_cpu * 1e6,
            "single_us": single * 1e6,
            "single_cpu_us": single_cpu * 1e6,
            "not_ok": int((~res.ok).sum()),
            "rms_err_px": rms_err(res.x_px, res.y_px, tx, ty),
            "rms_err_peer_subset_px": rms_err(
                res.x_px[:n_peer], res.y_px[:n_peer], tx[:n_peer], ty[:n_peer]
            ),
        }
    peer_s, peer_cpu_s, peer_err = photutils_peer(
        ref, win[:n_peer], tx[:n_peer], ty[:n_peer], noise
    )
    rows["photutils PSFPhotometry"] = {
        "batch_us": peer_s * 1e6,
        "batch_cpu_us": peer_cpu_s * 1e6,
        "single_us": float("nan"),
        "single_cpu_us": float("nan"),
        "not_ok": 0,
        "rms_err_px": float("nan"),
        "rms_err_peer_subset_px": peer_err,
    }
    # the S-curve analysis: 231 x 20 windows, the six algorithms as the procedure builds them
    scurve_win = make_stars(rend, 231 * 20, 231, snr=300.0, seed=13)[0]
    six = {
        k: algorithms[k]
        for k in ("cog", "cog_threshold", "cog_sine", "gauss")
        + ("resampling (weighted)", "epsf_model (weighted)")
    }
    scurve_s, scurve_cpu_s = time_scurve(six, scurve_win, repeats)

    print(f"{n} stars, 5 x 5 windows, SNR 100, one core; photutils on the first {n_peer}")
    print(
        f"{'algorithm':24s} {'batch us/star':>14s} {'(CPU)':>7s} {'single us':>10s} {'(CPU)':>7s}"
        f" {'not ok':>7s} {'RMS err px':>11s} {'RMS err (subset)':>17s}"
    )
    for name, r in rows.items():
        print(
            f"{name:24s} {r['batch_us']:14.1f} {r['batch_cpu_us']:7.1f} {r['single_us']:10.1f}"
            f" {r['single_cpu_us']:7.1f} {r['not_ok']:7d} {r['rms_err_px']:11.4f}"
            f" {r['rms_err_peer_subset_px']:17.4f}"
        )
    print(
        f"S-curve analysis (231 x 20 windows, six algorithms): {scurve_s:.2f} s "
        f"(CPU {scurve_cpu_s:.2f} s)"
    )
    cpu_ratio = {
        k: peer_cpu_s * 1e6 / rows[k]["batch_cpu_us"] for k in ("resampling", "epsf_model")
    }
    print(
        f"ratio to photutils (CPU): resampling {cpu_ratio['resampling']:.0f}x, default "
        f"epsf_model {cpu_ratio['epsf_model']:.0f}x (target >= 100x); S-curve target < 3 s"
    )
    res_us = rows["resampling"]["batch_us"]
    mod_us = rows["epsf_model"]["batch_us"]
    single_max = max(rows[k]["single_us"] for k in ("resampling", "epsf_model"))
    summary = {
        "n_stars": n,
        "rows": rows,
        "resampling_batch_us": res_us,
        "resampling_target_50us_met": res_us <= 50.0,
        "epsf_model_batch_us": mod_us,
        "epsf_model_target_25us_met": mod_us <= 25.0,
        "single_call_target_150us_met": single_max <= 150.0,
        "scurve_analysis_s": scurve_s,
        "scurve_analysis_cpu_s": scurve_cpu_s,
        "scurve_target_3s_met": scurve_s <= 3.0,
        "speedup_vs_photutils": peer_s * 1e6 / res_us,
        "epsf_model_speedup_vs_photutils": peer_s * 1e6 / mod_us,
        "speedup_vs_photutils_cpu": cpu_ratio["resampling"],
        "epsf_model_speedup_vs_photutils_cpu": cpu_ratio["epsf_model"],
        "speedup_target_100x_met": min(peer_s * 1e6 / res_us, peer_s * 1e6 / mod_us) >= 100.0,
        "resampling_at_least_as_accurate_as_photutils": rows["resampling (weighted)"][
            "rms_err_peer_subset_px"
        ]
        <= peer_err,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
