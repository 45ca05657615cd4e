"""Out-of-family robustness (issue 10 B): the S-curve RMS of every centroid algorithm on the
benches of configs/sim-foreign-*.toml (and the in-family sim-cao2019), noise off and on,
truth-scored (the `truth` section of the S-curve results), x / y in px.

Reference line: plain resampling at the commanded offsets, i.e. the `resampling` centroider with
a reference built by `build_reference_epsf` from the run's own grid images at their commanded
offsets only (no `actual=`, no pupil-model registration), applied to the same scan windows and
scored against the same truth. The noise-off runs state the cao bench's pixel noise
(`read_noise_adu`, `gain_e_per_adu`), since there is none to estimate.

    .venv/bin/python bench/robustness.py [--benches band,...] [--noise off,on] [--small]
        [-p frames_per_position=10 ...] [--out DIR]

``--small`` runs the reduced scan of the CI test (tests/procedures/test_foreign_benches.py).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from station.analysis.centroid import NoiseModel
from station.analysis.centroiders import ALGORITHMS, make_centroider
from station.analysis.epsf import build_reference_epsf
from station.analysis.windows import cut_windows
from station.app.runner import run_single
from station.config import load_config_dict
from station.runfile import Run

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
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


def reference_line_rms(run_dir: Path) -> tuple[float, float]:
    """Truth-scored S-curve RMS (x, y) px of plain resampling at the commanded grid offsets."""
    run = Run.open(run_dir)
    section = json.loads((Path(run_dir) / "results.json").read_text())["scurve"]
    steps = list(run.steps())
    dark = [s for s in steps if s.meta.get("role") == "dark"][-1].mean_frame()
    grid = [s for s in steps if s.meta.get("role") == "grid"]
    scan = [s for s in steps if s.meta.get("role") == "scan"]
    size = run.params["reference_window_px"]["value"]
    star_col, star_row = grid[0].meta["star_px"]
    c_lo = int(round(star_col)) - grid[0].roi.col0 - size // 2
    r_lo = int(round(star_row)) - grid[0].roi.row0 - size // 2
    images = np.stack(
        [(s.mean_frame() - dark)[r_lo : r_lo + size, c_lo : c_lo + size] for s in grid]
    )
    dx = np.array([s.meta["spot_offset_px"][0] for s in grid])
    dy = np.array([s.meta["spot_offset_px"][1] for s in grid])
    reference = build_reference_epsf(images, dx, dy)
    model = section["noise_model"]
    noise = NoiseModel(model["read_noise_adu"], model["gain_e_per_adu"], model["bias_adu"])
    centroider = make_centroider("resampling", reference=reference, noise=noise)
    window_px = run.params["window_px"]["value"]
    parts = [cut_windows(s.frames, s.roi.col0, s.roi.row0, window_px) for s in scan]
    windows = np.concatenate([p[0] for p in parts])
    col0 = np.concatenate([p[1] for p in parts])
    row0 = np.concatenate([p[2] for p in parts])
    saturation = 2 ** run_config_bit_depth(run) - 1
    result = centroider(windows, col0, row0, saturation_adu=saturation)
    xy = np.column_stack([result.x_px, result.y_px]).reshape(len(scan), scan[0].n_frames, 2)
    return _rms(xy.mean(axis=1) - run.load_array("scurve")["truth_px"])


def run_config_bit_depth(run: Run) -> int:
    return int(tomllib.loads(run.config_text())["sensor"].get("bit_depth", 12))


def bench_rms(run_dir: Path) -> dict[str, tuple[float, float]]:
    """Truth-scored RMS (x, y) px per algorithm, and the reference line, of one run."""
    section = json.loads((Path(run_dir) / "results.json").read_text())["scurve"]
    table = {
        name: (stats["rms_x_px"], stats["rms_y_px"]) for name, stats in section["truth"].items()
    }
    table[REFERENCE_LINE] = reference_line_rms(run_dir)
    table["default"] = table[section["default_algorithm"]]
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
            table = bench_rms(run_bench(bench, noise, out, params))
            label = "noise on" if noise else "noise off"
            results[bench][label] = table
            print(f"\n{bench}, {label} ({time.perf_counter() - start:.0f} s), truth-scored RMS px")
            for name, (rx, ry) in table.items():
                if name != "default":
                    print(f"  {name:45s} {rx:.4f} / {ry:.4f}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
