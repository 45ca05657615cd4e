"""Speed and memory of the sky check (issue 21, part D), on demand, not a timed test.

    PYTHONPATH=. python bench/sky_check.py --calibration CAL_RUN --frames FRAMES_DIR [--memory]

Times each step of `station sky` per frame on one core (reading the frame, detection and
windows, centroids, identification by tetra3rs, attitude fits of the calibrated and classic
lines), prints the median per step, their sum and each step's share; the target is a median
of at most 1 s per frame on the He bench's 2336 x 2336 frames. With `--truth` it scores the
station's centroids and tetra3rs's own `extract_centroids` on the same frames against the true
star pixels of truth.json (unsaturated stars both found within 1.5 px). With `--memory` it
also runs `station sky` on the folder in a child process and prints its peak resident memory
(target 500 MB over 100 frames).
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from drivers.camera_files import load_frame  # noqa: E402
from procedures.sky.analysis import _centroids  # noqa: E402
from procedures.sky.calibration import load_calibration, tetra3_camera  # noqa: E402
from procedures.sky.catalog import read_catalog, solver_database  # noqa: E402
from procedures.sky.detect import detect_stars  # noqa: E402
from procedures.sky.lines import classic_directions, image_centre, line_figures  # noqa: E402
from procedures.sky.places import julian_year  # noqa: E402


def step_times(cal_dir: Path, frames_dir: Path, limit: int) -> dict[str, list[float]]:
    import tetra3rs

    cal = load_calibration(cal_dir)
    rows = list(csv.DictReader((frames_dir / "frames.csv").open()))
    darks = [load_frame(frames_dir / r["file"]) for r in rows if r["role"] == "dark"]
    dark = np.median(np.stack(darks), axis=0).astype(np.float32) if darks else 0.0
    fov = np.degrees(2 * np.arctan(cal.width_px / 2 / cal.export.focal_length_px))
    db, _, _ = solver_database(round(fov * 1.1, 2), round(fov * 0.9, 2), 6.5)
    cat = read_catalog(7.0)
    camera = tetra3_camera(cal.export)
    saturation = 2**cal.config.sensor.bit_depth - 1
    times: dict[str, list[float]] = {k: [] for k in ("read", "detect", "centroid", "identify",
                                                     "attitude")}  # fmt: skip
    for row in [r for r in rows if r["role"] == "sky"][:limit]:
        t0 = time.perf_counter()
        raw = load_frame(frames_dir / row["file"])
        t1 = time.perf_counter()
        det = detect_stars(raw, dark, cal.window_px, saturation)
        t2 = time.perf_counter()
        xy, _, ok = _centroids(cal, det)
        t3 = time.perf_counter()
        rows_ok = np.flatnonzero(ok)
        centred, flux = xy[rows_ok] - image_centre(cal), det.flux_adu[rows_ok]
        cents = [
            tetra3rs.Centroid(float(x), float(y), brightness=float(b))
            for (x, y), b in zip(centred, flux, strict=True)
        ]
        solve = db.solve_from_centroids(cents, camera_model=camera, fov_max_error_deg=1.0)
        t4 = time.perf_counter()
        if solve:
            matched = rows_ok[np.asarray(solve.matched_centroids, dtype=int)]
            keep = ~det.saturated[matched]
            matched = matched[keep]
            ids = np.asarray(solve.matched_catalog_ids, dtype=np.int64)[keep]
            reference = cat.directions(ids, julian_year(row["time_utc"]))
            for body in (cal.direction_map(xy[matched]), classic_directions(cal, xy[matched])):
                line_figures(body, reference)
        t5 = time.perf_counter()
        for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            times[key].append(dt)
        print(f"{row['file']}: {len(det.windows)} windows, identified {bool(solve)}, "
              f"{t5 - t0:.3f} s", flush=True)  # fmt: skip
    return times


def peer_centroids(cal_dir: Path, frames_dir: Path, truth_file: Path, limit: int) -> None:
    """RMS error (px per axis) of the station's and tetra3rs's centroids against the truth, on
    the stars both find (unsaturated, within 1.5 px of a true pixel)."""
    import json

    import tetra3rs

    cal = load_calibration(cal_dir)
    truth = {Path(f["file"]).name: f for f in json.loads(truth_file.read_text())["frames"]}
    rows = list(csv.DictReader((frames_dir / "frames.csv").open()))
    darks = [load_frame(frames_dir / r["file"]) for r in rows if r["role"] == "dark"]
    dark = np.median(np.stack(darks), axis=0).astype(np.float32)
    saturation = 2**cal.config.sensor.bit_depth - 1
    errors: dict[str, list[np.ndarray]] = {"station": [], "tetra3rs": []}
    for row in [r for r in rows if r["role"] == "sky"][:limit]:
        raw = load_frame(frames_dir / row["file"])
        det = detect_stars(raw, dark, cal.window_px, saturation)
        xy, _, ok = _centroids(cal, det)
        ours = xy[ok & ~det.saturated]
        found = tetra3rs.extract_centroids(raw.astype(np.float32) - dark, sigma_threshold=5.0)
        theirs = np.array([[c.x, c.y] for c in found.centroids]).reshape(-1, 2) + image_centre(cal)
        stars = [s for s in truth[Path(row["file"]).name]["stars"]
                 if s["on_sensor"] and not s["saturated"]]  # fmt: skip
        true_xy = np.array([[s["x_px"], s["y_px"]] for s in stars])

        def nearest(points, true_xy=true_xy):
            d = np.linalg.norm(true_xy[:, None] - points[None], axis=2)
            k = d.argmin(axis=1)
            return k, d[np.arange(len(d)), k] < 1.5

        k1, m1 = nearest(ours)
        k2, m2 = nearest(theirs)
        both = m1 & m2
        errors["station"].append(ours[k1[both]] - true_xy[both])
        errors["tetra3rs"].append(theirs[k2[both]] - true_xy[both])
    for name, err in errors.items():
        e = np.concatenate(err)
        rms = np.sqrt(np.mean(e**2, axis=0))
        print(f"centroids {name:8s}: {len(e)} stars, RMS error x {rms[0]:.4f} y {rms[1]:.4f} px")


def peak_memory_mb(cal_dir: Path, frames_dir: Path) -> tuple[float, float]:
    """Peak RSS (MB) and wall time (s) of `station sky` on the folder, in a child process."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "station", "sky", str(frames_dir), "--calibration",
             str(cal_dir), "--out", str(Path(tmp) / "sky"), "--no-report"],
            check=True,
        )  # fmt: skip
        wall = time.perf_counter() - t0
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calibration", type=Path, required=True)
    parser.add_argument("--frames", type=Path, required=True)
    parser.add_argument("--limit", type=int, default=20, help="sky frames timed")
    parser.add_argument("--memory", action="store_true", help="peak memory of `station sky`")
    parser.add_argument("--truth", type=Path, default=None, help="truth.json: peer centroids")
    args = parser.parse_args()
    times = step_times(args.calibration, args.frames, args.limit)
    medians = {k: float(np.median(v)) for k, v in times.items()}
    total = float(np.median(np.sum([times[k] for k in times], axis=0)))
    print(f"median per frame, all steps: {total:.3f} s (target <= 1 s)")
    for key, value in medians.items():
        print(f"  {key:9s} {value:.3f} s  ({100 * value / sum(medians.values()):.0f} %)")
    if args.truth is not None:
        peer_centroids(args.calibration, args.frames, args.truth, args.limit)
    if args.memory:
        peak, wall = peak_memory_mb(args.calibration, args.frames)
        print(f"station sky: peak RSS {peak:.0f} MB (target <= 500 MB), {wall:.0f} s wall")


if __name__ == "__main__":
    main()
