"""Benchmark: coverage of the distortion procedure's stated uncertainties (issue: GUM-S1 study)
and the speed-up of the study with 2 workers against 1.

Two parts, each optional:
- ``--trials N`` (default 400): one `station study` of the distortion procedure on
  `configs/sim-he2011.toml` at a reduced size (``REDUCED`` below, documented in the output), on a
  local cluster of ``--workers`` workers; prints the coverage table, the 2-D region coverage, the
  wall time and the median trial time, and one JSON line.
- ``--speedup N``: the same study of N trials with 1 worker and with 2 workers, wall time of
  each, and the ratio (target >= 1.7 on this 2-core machine).

Run on an idle machine: ``.venv/bin/python bench/study_coverage.py --trials 400 -p model=brown``
and ``.venv/bin/python bench/study_coverage.py --trials 0 --speedup 16``.

``-p model=brown`` states the camera model (the bench's lens is of the Brown family): the stated
u is then the fit's and the stated specifications' (the model-selection spread is reported, not
counted; docs/results.md). Without it the model is selected per trial and u includes the
model-selection contribution (docs/study.md gives both figures).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from station.app import study as studies
from station.config import load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# reduced size: 11 x 11 field points, 5 frames per point, a 5-frame reference per trial, roll
# circles off (the principal point then comes from the joint fit alone)
REDUCED = {
    "grid_n": "11",
    "frames_per_point": "5",
    "reference_frames": "5",
    "dark_frames": "5",
    "roll_steps": "0",
}


def one_study(out: Path, trials: int, workers: int, params: dict, seed: int) -> tuple[dict, float]:
    config = load_config(CONFIGS / "sim-he2011.toml")
    study_dir = out / f"study-{workers}w-{trials}"
    header = studies.create_study(study_dir, "distortion", config, trials, params, seed)
    started = time.monotonic()

    def progress(record, n_done, n_total):
        if n_done % 10 == 0 or n_done == n_total:
            print(f"  {n_done}/{n_total} trials, {time.monotonic() - started:7.1f} s", flush=True)

    results = studies.run_trials(study_dir, header, workers=workers, on_trial=progress)
    wall_s = time.monotonic() - started
    summary, _ = studies.summarize(study_dir, header, results)
    return summary, wall_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=400)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--speedup", type=int, default=0, help="trials of the speed-up test")
    parser.add_argument("--seed", type=int, default=5000)
    parser.add_argument("-p", action="append", default=[], help="procedure parameter key=value")
    args = parser.parse_args()
    params = {**REDUCED, **dict(item.split("=", 1) for item in args.p)}
    report: dict = {"bench": "study_coverage", "params": params}
    with tempfile.TemporaryDirectory() as tmp:
        if args.trials:
            summary, wall_s = one_study(Path(tmp), args.trials, args.workers, params, args.seed)
            print(
                f"{summary['trials_done']} trials done, {summary['trials_failed']} failed, "
                f"wall {wall_s:.0f} s, median trial {summary['median_trial_s']:.1f} s"
            )
            print(
                f"{'quantity':20s} {'bias':>10s} {'spread':>10s} {'mean u':>10s} "
                f"{'z rms':>6s} {'1 sigma':>8s} {'U (k=2)':>8s}"
            )
            for c in summary["coverage"]:
                print(
                    f"{c['name']:20s} {c['bias']:+10.4f} {c['spread']:10.4f} "
                    f"{c['mean_sigma']:10.4f} {c['z_rms']:6.2f} {c['within_1_sigma']:8.3f} "
                    f"{c['within_U']:8.3f}"
                )
            for r in summary["regions"]:
                print(f"{r['name']} 2-D region at {r['nominal']:.4f}: {r['within']:.3f}")
            for v in summary["verdicts"]:
                print(("  " if v["ok"] else "! ") + v["text"])
            report.update(
                coverage=summary["coverage"],
                regions=summary["regions"],
                wall_s=wall_s,
                median_trial_s=summary["median_trial_s"],
            )
        if args.speedup:
            walls = {}
            for workers in (1, 2):
                _, walls[workers] = one_study(Path(tmp), args.speedup, workers, params, args.seed)
                print(f"{args.speedup} trials on {workers} worker(s): {walls[workers]:.1f} s")
            print(f"speed-up 2 workers / 1 worker: {walls[1] / walls[2]:.2f} (target >= 1.7)")
            report.update(
                speedup_trials=args.speedup,
                wall_1_worker_s=walls[1],
                wall_2_workers_s=walls[2],
                speedup=walls[1] / walls[2],
            )
    print(json.dumps(report))


if __name__ == "__main__":
    main()
