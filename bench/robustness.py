"""Out-of-family robustness (issue 10 B): the S-curve RMS of every centroid algorithm on the
benches of station/configs/sim-foreign-*.toml (and the in-family sim-cao2019), noise off and on,
truth-scored (the `truth` section of the S-curve results), x / y in px.

Reference line: plain resampling at the commanded offsets, i.e. the `resampling` centroider with
a reference built by `build_reference_epsf` from the run's own grid images at their commanded
offsets only (no `actual=`, no pupil-model registration), applied to the same scan windows and
scored against the same truth (on a phase scan, the default, over its phase nodes as the
procedure scores every algorithm). The noise-off runs state the cao bench's pixel noise
(`read_noise_adu`, `gain_e_per_adu`), since there is none to estimate.

    .venv/bin/python bench/robustness.py [--benches band,...] [--noise off,on] [--small]
        [-p frames_per_position=10 ...] [--out DIR]

``--small`` runs the reduced scan of the CI test (tests/procedures/test_foreign_benches.py).

Noise on, it also prints each algorithm's random error (single-frame scatter pooled over the scan
positions) over the Cramer-Rao bound of one frame's position, the bound computed twice: from the
run's estimated reference ePSF (the results' ``cramer_rao``) and from the true ePSF, the
simulator's renderer of the run's recorded truth optics (`true_cramer_rao`).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from procedures.scurve import phase_nodes
from procedures.scurve.results import SECTION, ScurveResults
from sim_backend.world import SimWorld
from station.analysis.centroid import NoiseModel
from station.analysis.centroiders import ALGORITHMS, make_centroider
from station.analysis.cramer_rao import cramer_rao_position, fit_flux_background, pooled_bound_px
from station.analysis.epsf import build_reference_epsf
from station.analysis.scurve import phase_scurve
from station.analysis.windows import cut_position_windows, cut_windows, dark_over
from station.app.runner import run_single
from station.config import load_config_dict, load_config_text
from station.errors import ConfigError
from station.runfile import Run

CONFIGS = Path(__file__).resolve().parents[1] / "station" / "configs"
BENCHES = tuple(
    sorted(p.stem.removeprefix("sim-foreign-") for p in CONFIGS.glob("sim-foreign-*.toml"))
)
REFERENCE_LINE = "plain resampling at the commanded offsets"
# the cao bench's pixel noise (5 e- read noise, 2 e-/ADU), stated for noise-free runs
STATED_NOISE = {"read_noise_adu": 2.5, "gain_e_per_adu": 2.0}
# the CI test's reduced scan, a grid scan (``scan = grid``; the default phase scan visits every
# phase 16 times, which a truth-scored noise-free comparison does not need): 11 x 11 positions
# 0.1 px apart (every sub-pixel phase of the full scan; a coarser step lands on the S-curve's
# zeros), 2 frames a position: with noise off the frames of a step are identical, so the mean
# is that of the full scan's. The reference grid and the dark keep the default frame counts: the
# stated noise of a grid image's mean, which the registration and the model order are judged
# against, falls with the frames averaged.
SMALL = {
    "scan": "grid",
    "span_x_px": 1.0,
    "span_y_px": 1.0,
    "step_px": 0.1,
    "frames_per_position": 2,
}


def config_of(bench: str, noise: bool):
    """The bench's config (`bench` = a sim-foreign-* suffix or a full config stem)."""
    stem = bench if (CONFIGS / f"{bench}.toml").exists() else f"sim-foreign-{bench}"
    data = tomllib.loads((CONFIGS / f"{stem}.toml").read_text(encoding="utf-8"))
    data["sim"]["detector"]["noise"] = noise
    return load_config_dict(data, stem)


def run_bench(bench: str, noise: bool, out: Path, params: dict) -> Path:
    """One S-curve run of every registered algorithm; returns its run directory."""
    values = {"algorithms": ",".join(ALGORITHMS), **params}
    if not noise:
        values.update(STATED_NOISE)
    name = f"{bench}-{'noisy' if noise else 'clean'}"
    return run_single(
        "scurve",
        config_of(bench, noise),
        out,
        values,
        name=name,
        progress_mode="quiet",
        report=False,
    )


def _rms(errors_px: np.ndarray) -> tuple[float, float]:
    centred = errors_px - errors_px.mean(axis=0)
    rms = np.sqrt(np.mean(centred**2, axis=0))
    return float(rms[0]), float(rms[1])


def _scurve_results(run_dir: Path) -> ScurveResults:
    """The run's S-curve section, read through the procedure's typed results."""
    results = json.loads((Path(run_dir) / "results.json").read_text())
    return ScurveResults.from_json(results.get(SECTION))


def reference_line_rms(run_dir: Path) -> tuple[float, float]:
    """Truth-scored S-curve RMS (x, y) px of plain resampling at the commanded grid offsets."""
    run = Run.open(run_dir)
    section = _scurve_results(run_dir)
    steps = list(run.steps())
    dark = [s for s in steps if s.meta.get("role") == "dark"][-1].mean_frame()
    grid = [s for s in steps if s.meta.get("role") == "grid"]
    scan = [s for s in steps if s.meta.get("role") == "scan"]
    size = run.params["reference.window_px"]["value"]
    star_col, star_row = grid[0].meta["star_px"]
    c_lo = int(round(star_col)) - grid[0].roi.col0 - size // 2
    r_lo = int(round(star_row)) - grid[0].roi.row0 - size // 2
    images = np.stack(
        [(s.mean_frame() - dark)[r_lo : r_lo + size, c_lo : c_lo + size] for s in grid]
    )
    dx = np.array([s.meta["spot_offset_px"][0] for s in grid])
    dy = np.array([s.meta["spot_offset_px"][1] for s in grid])
    reference = build_reference_epsf(images, dx, dy)
    model = section.noise_model
    noise = NoiseModel(model.read_noise_adu, model.gain_e_per_adu, model.bias_adu)
    centroider = make_centroider("resampling", reference=reference, noise=noise)
    window_px = run.params["window_px"]["value"]
    parts = [cut_windows(s.frames, s.roi.col0, s.roi.row0, window_px) for s in scan]
    windows = np.concatenate([p[0] for p in parts])
    col0 = np.concatenate([p[1] for p in parts])
    row0 = np.concatenate([p[2] for p in parts])
    saturation = 2 ** run_config_bit_depth(run) - 1
    result = centroider(windows, col0, row0, saturation_adu=saturation)
    xy = np.column_stack([result.x_px, result.y_px]).reshape(len(scan), scan[0].n_frames, 2)
    errors = xy.mean(axis=1) - run.load_array("scurve")["truth_px"]
    if "visit" in scan[0].meta:  # a phase scan: over its nodes, as the procedure scores it
        curve = phase_scurve(*phase_nodes(scan), errors)
        return float(curve.rms_px[0]), float(curve.rms_px[1])
    return _rms(errors)


def run_config_bit_depth(run: Run) -> int:
    return int(tomllib.loads(run.config_text())["sensor"].get("bit_depth", 12))


def bench_rms(run_dir: Path) -> dict[str, tuple[float, float]]:
    """Truth-scored RMS (x, y) px per algorithm, and the reference line, of one run."""
    section = _scurve_results(run_dir)
    table = {name: (row.rms_x_px, row.rms_y_px) for name, row in (section.truth or {}).items()}
    table[REFERENCE_LINE] = reference_line_rms(run_dir)
    table["default"] = table[section.default_algorithm]
    return table


def true_cramer_rao(run_dir: Path) -> tuple[float, float]:
    """Single-frame Cramer-Rao bound (x, y) px from the TRUE ePSF, pooled over the scan positions
    as the random error is (root mean square of the per-position bounds).

    Per position: the simulator's renderer (rebuilt from the run's config and checked against the
    optics truth the run recorded) at the mean true spot position, flux and background
    least-squares fitted (electrons, the true gain) to the mean dark-subtracted window that the
    algorithms saw, flux and background free; pixel variance: the signal, the background and
    the dark current's electrons, the true read noise and the ADC's gain**2 / 12.
    """
    run = Run.open(run_dir)
    world = SimWorld(load_config_text(run.config_text(), f"{run_dir}/config.toml"))
    recorded = run.header["truth"]["optics"]
    if json.loads(json.dumps(world.truth()["optics"])) != recorded:
        raise ConfigError(
            [f"{run_dir}: the config's simulator optics differ from the truth the run recorded"],
            "robustness",
            "Score the run with the config it was taken with.",
        )
    spec = world.detector.spec
    read_e = float(np.hypot(spec.read_noise_e, spec.gain_e_per_adu / np.sqrt(12)))
    steps = list(run.steps())
    dark = [s for s in steps if s.meta.get("role") == "dark"][-1]
    dark_mean = dark.mean_frame()
    scan = [s for s in steps if s.meta.get("role") == "scan"]
    dark_e = spec.dark_current_e_per_s * scan[0].camera_meta["exposure_ms"] * 1e-3
    truth_px = run.load_array("scurve")["truth_px"]
    window_px = run.params["window_px"]["value"]
    sigma = np.empty((len(scan), 2))
    for k, step in enumerate(scan):
        over = dark_over(dark_mean, dark.roi.col0, dark.roi.row0, step.roi)
        windows, col0, row0, _ = cut_position_windows(
            step.frames, step.roi.col0, step.roi.row0, window_px, over
        )
        roi = (int(col0[0]), int(row0[0]), window_px, window_px)
        spot = world.spot_at_pixel(*truth_px[k])

        def model(x, y, roi=roi, field=spot.field):
            return world.renderer.render(x, y, roi, 1.0, field=field)

        x, y = truth_px[k]
        flux_e, background_e = fit_flux_background(
            model(x, y), windows.mean(axis=0) * spec.gain_e_per_adu
        )
        bound = cramer_rao_position(model, x, y, flux_e, background_e + dark_e, read_e)
        sigma[k] = bound.sigma_x_px, bound.sigma_y_px
    pooled = pooled_bound_px(sigma)
    return float(pooled[0]), float(pooled[1])


def cramer_rao_table(run_dir: Path) -> dict[str, dict]:
    """Random error (x, y) px per algorithm and its ratio to the bound from the estimated
    (the results' ``cramer_rao``) and from the true ePSF (`true_cramer_rao`)."""
    section = _scurve_results(run_dir)
    estimated = (section.cramer_rao["sigma_x_px"], section.cramer_rao["sigma_y_px"])
    true = true_cramer_rao(run_dir)
    table: dict[str, dict] = {"bound": {"estimated": estimated, "true": true}}
    for name, row in section.algorithms.items():
        random = (row.random_x_px, row.random_y_px)
        table[name] = {
            "random": random,
            "ratio_estimated": tuple(r / b for r, b in zip(random, estimated, strict=True)),
            "ratio_true": tuple(r / b for r, b in zip(random, true, strict=True)),
        }
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benches", default=",".join(("sim-cao2019",) + BENCHES))
    parser.add_argument("--noise", default="off,on", help="off, on or off,on")
    parser.add_argument("--small", action="store_true", help="the CI test's reduced scan")
    parser.add_argument("-p", action="append", default=[], help="S-curve parameter name=value")
    parser.add_argument("--out", type=Path, default=None, help="keep the runs here")
    args = parser.parse_args()
    params = dict(SMALL) if args.small else {}
    for item in args.p:
        key, _, value = item.partition("=")
        params[key.strip()] = json.loads(value)
    out = args.out or Path(tempfile.mkdtemp(prefix="robustness-"))
    benches = [b.strip() for b in args.benches.split(",") if b.strip()]
    results: dict[str, dict] = {}
    for bench in benches:
        results[bench] = {}
        for noise in [n.strip() == "on" for n in args.noise.split(",")]:
            start = time.perf_counter()
            run_dir = run_bench(bench, noise, out, params)
            table = bench_rms(run_dir)
            label = "noise on" if noise else "noise off"
            results[bench][label] = table
            print(f"\n{bench}, {label} ({time.perf_counter() - start:.0f} s), truth-scored RMS px")
            for name, (rx, ry) in table.items():
                if name != "default":
                    print(f"  {name:45s} {rx:.4f} / {ry:.4f}")
            if noise:
                crb = cramer_rao_table(run_dir)
                results[bench]["cramer_rao"] = crb
                (ex, ey), (tx, ty) = crb["bound"]["estimated"], crb["bound"]["true"]
                print(
                    f"  Cramer-Rao bound x / y px: estimated ePSF {ex:.5f} / {ey:.5f}, "
                    f"true ePSF {tx:.5f} / {ty:.5f}; random / bound (estimated, true):"
                )
                for name, row in crb.items():
                    if name != "bound":
                        (qx, qy), (rx, ry) = row["ratio_estimated"], row["ratio_true"]
                        print(f"  {name:45s} {qx:.3f} / {qy:.3f}, {rx:.3f} / {ry:.3f}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
