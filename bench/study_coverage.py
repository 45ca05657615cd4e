"""Benchmark: coverage of the distortion procedure's stated uncertainties (issue: GUM-S1 study)
and the speed-up of the study with 2 workers against 1.

Two parts, each optional:
- ``--trials N`` (default 400): one `station study` of the distortion procedure on
  the shipped `sim-he2011` at a reduced size (``REDUCED`` below, documented in the output), on a
  local cluster of ``--workers`` workers; prints the coverage table, the 2-D region coverage, the
  wall time and the median trial time, and one JSON line.
- ``--speedup N``: the same study of N trials with 1 worker and with 2 workers, wall time of
  each, and the ratio (target >= 1.7 on this 2-core machine).

Run on an idle machine: ``.venv/bin/python bench/study_coverage.py --trials 400 -p model=brown``
and ``.venv/bin/python bench/study_coverage.py --trials 0 --speedup 16``.

``--rescore STUDY_DIR`` (with ``--trials 0``): the S-curve budgets of the installed
`procedures.budgets` evaluated again on the budget inputs an existing `station study scurve`
recorded with each trial (``checks.budget_inputs``), scored as the study scores them
(each procedure's `study_scored`), and the coverage table printed: a budget changed after a study
ran is checked on the same trials without running them again (docs/study.md).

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
from station.app.presets import preset
from station.config import load_config

CONFIGS = Path(__file__).resolve().parents[1] / "station" / "configs"
# reduced size: 11 x 11 field points, 5 frames per point, a 5-frame reference per trial, roll
# circles off (the principal point then comes from the joint fit alone)
REDUCED = preset("distortion", "study-grid11")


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


def rescore(study_dir: Path) -> dict:
    """The coverage summary of a finished S-curve study with its budgets evaluated again by the
    installed `procedures.budgets` on each trial's recorded budget inputs."""
    from procedures.budgets import _scurve_budgets  # noqa: PLC0415
    from procedures.scurve import Scurve  # noqa: PLC0415
    from station.analysis.uncertainty import budgets_dict  # noqa: PLC0415
    from station.config import load_config_text  # noqa: PLC0415

    header = studies.open_study(study_dir)
    config = load_config_text(header["config_toml"], f"{study_dir}/study.json")
    trials = {}
    for k, record in studies.read_trials(study_dir).items():
        if record.get("status") != "done":
            trials[k] = record
            continue
        inputs = record["checks"]["budget_inputs"]
        n_pos, n_frames = inputs["positions"], inputs["frames_per_position"]
        section = {
            "algorithms": inputs["algorithms"],
            "truth": inputs["truth"],
            "uncertainty": {
                "algorithms": {
                    name: budgets_dict(_scurve_budgets(stats, n_pos, n_frames, config, None))
                    for name, stats in inputs["algorithms"].items()
                }
            },
        }
        quantities = Scurve.study_scored(section)
        trials[k] = {**record, "quantities": [q.__dict__ for q in quantities]}
    with tempfile.TemporaryDirectory() as tmp:
        summary, _ = studies.summarize(Path(tmp), header, trials)
    return summary


def print_summary(summary: dict) -> None:
    print(
        f"{'quantity':36s} {'bias':>9s} {'spread':>8s} {'mean u':>8s} {'z rms':>5s} "
        f"{'within u (95 % CI)':>20s} {'within U (95 % CI)':>20s}"
    )
    for c in summary["coverage"]:
        one, big = c["within_1_sigma_ci95"], c["within_U_ci95"]
        print(
            f"{c['name']:36s} {c['bias']:+9.5f} {c['spread']:8.5f} {c['mean_sigma']:8.5f} "
            f"{c['z_rms']:5.2f} {c['within_1_sigma']:6.3f} ({one[0]:.3f}-{one[1]:.3f}) "
            f"{c['within_U']:6.3f} ({big[0]:.3f}-{big[1]:.3f})"
        )
    for f in summary.get("flags", []):
        lo, hi = f["rate_ci95"]
        print(f"flagged by {f['check']}: {f['flagged']}/{f['trials']} ({lo:.3f}-{hi:.3f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=400)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--speedup", type=int, default=0, help="trials of the speed-up test")
    parser.add_argument("--seed", type=int, default=5000)
    parser.add_argument("-p", action="append", default=[], help="procedure parameter key=value")
    parser.add_argument("--rescore", type=Path, default=None, help="S-curve study directory")
    args = parser.parse_args()
    if args.rescore is not None:
        summary = rescore(args.rescore)
        print(f"{summary['trials_done']} trials of {args.rescore}, budgets re-evaluated")
        print_summary(summary)
        return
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
