"""Peak memory of `station export` (HDF5 and one-file FITS), `station import --hdf5`,
`read_fits_run` and the restore of `station import --fits-run` (without its re-analysis) for
runs of 200 and 2,000 steps: flat if they stream step by step (prints, asserts nothing).

.venv/bin/python bench/export_memory.py [--steps 200 2000] [--frames 20] [--window-px 32]

The runs are synthesised with the run-file primitives (random uint16 frames, no simulator).
Each measurement runs in a fresh subprocess: `peak traced` is tracemalloc's peak of Python and
numpy allocations during the call, `max RSS` the process's ru_maxrss (interpreter, h5py and
astropy included), against `run data`, the size of all frames of the run.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from station.devices import Roi  # noqa: E402
from station.runfile import Run, StepRecord  # noqa: E402

COLLIMATOR = {"shutter_open": True, "intensity": 0.5, "temperature_c": 24.0, "lamp_hours": 1.0}


def synthesise(path: Path, n_steps: int, n_frames: int, window_px: int) -> Run:
    """A run of `n_steps` steps of `n_frames` random frames of `window_px` square."""
    run = Run.create(path, {"run_id": path.name, "procedure": {"name": "synthetic"}})
    rng = np.random.default_rng(0)
    with run.open_event_log() as log:
        log.append("start", pid=0, host="bench")
        for index in range(1, n_steps + 1):
            pose = {"X": 1e-3 * index, "Y": 0.0, "Z": 0.0, "U": 0.0, "V": 0.0, "W": 0.0}
            shape = (n_frames, window_px, window_px)
            run.write_step(
                StepRecord(
                    index=index,
                    label=f"grid {index}",
                    meta={"role": "grid"},
                    pose_commanded=pose,
                    pose_readback=pose,
                    frames=rng.integers(0, 4096, size=shape, dtype=np.uint16),
                    timestamps_s=np.arange(n_frames) * 0.01 + index,
                    roi=Roi(100, 100, window_px, window_px),
                    collimator=COLLIMATOR,
                    exposure_ms=10.0,
                    t_start_s=float(index),
                    t_end_s=index + 0.5,
                )
            )
            log.append("checkpoint", index=index, file=f"steps/{index:06d}.npz")
        log.append("stop", status="success", message="synthetic", device=None)
    return run


def child(task: str, source: str, target: str) -> None:
    """One measurement, in this (fresh) process; prints JSON."""
    from station.run_fits import export_fits_run, read_fits_run, restore_fits_run
    from station.run_hdf5 import export_hdf5, restore_hdf5

    def read_fits(source: str, _target: str) -> None:
        for _record in read_fits_run(source)[2]:
            pass

    call = {
        "hdf5": export_hdf5,
        "fits-run": export_fits_run,
        "import --hdf5": restore_hdf5,
        "read fits-run": read_fits,
        "import --fits-run": restore_fits_run,
    }[task]
    tracemalloc.start()
    t0 = time.perf_counter()
    call(source, target)
    seconds = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux
    print(json.dumps({"peak_mb": peak / 2**20, "rss_mb": rss_mb, "seconds": seconds}))


def measure(task: str, source: Path, target: Path) -> dict:
    done = subprocess.run(
        [sys.executable, __file__, "--child", task, str(source), str(target)],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(done.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[200, 2000])
    parser.add_argument("--frames", type=int, default=20, help="frames per step")
    parser.add_argument("--window-px", type=int, default=32, help="square window side, px")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    print(f"{args.frames} frames of {args.window_px}x{args.window_px} px uint16 per step")
    print(
        f"{'steps':>6} {'run data':>9} {'task':>17} {'peak traced':>12} {'max RSS':>9} {'time':>7}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for n_steps in args.steps:
            base = Path(tmp) / f"n{n_steps}"
            run = synthesise(base / "run", n_steps, args.frames, args.window_px)
            data_mb = n_steps * args.frames * args.window_px**2 * 2 / 2**20
            tasks = (
                ("hdf5", run.path, base / "run.h5"),
                ("fits-run", run.path, base / "run.fits"),
                ("import --hdf5", base / "run.h5", base / "restored"),
                ("read fits-run", base / "run.fits", base),
                ("import --fits-run", base / "run.fits", base / "restored-fits"),
            )
            for task, source, target in tasks:
                m = measure(task, source, target)
                print(
                    f"{n_steps:>6} {data_mb:>6.1f} MB {task:>17} {m['peak_mb']:>9.1f} MB "
                    f"{m['rss_mb']:>6.0f} MB {m['seconds']:>6.1f}s"
                )


if __name__ == "__main__":
    main()
