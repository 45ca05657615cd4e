"""The full S-curve procedure on its grid scan (``scan = grid``: 21 x 11 positions x 20 frames, own
4 x 4 x 20 reference, all algorithms) on sim-cao2019 and sim-cao2019-lab, noise on and noise off,
through the real device channels of the simulated bench (the default phase scan's figures:
docs/results.md, "Phase scan"). Prints one table per run (RMS against the commanded moves and
against the simulator's truth, single-frame random error, peak to valley; px) and a final JSON line.

The noise-off run fixes the pixel noise model to the noisy run's estimate (with no noise there is
none to estimate, and the weighted fits' systematic depends on the weights).

    .venv/bin/python bench/scurve_procedure.py [--out DIR] [--configs sim-cao2019,...]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tomllib
from pathlib import Path

from procedures.scurve.results import SECTION, ScurveResults
from station.app.runner import run_single
from station.config import load_config_dict

CONFIGS = Path(__file__).resolve().parents[1] / "station" / "configs"
PAPER_PX = {
    "sim-cao2019": {"cog_threshold": 0.040, "resampling": 0.006},  # simulation (bg-free CoG)
    "sim-cao2019-lab": {"cog": 0.148, "cog_sine": 0.024, "resampling": 0.008},  # lab
}


def run_scurve(name: str, noise: bool, out: Path, params: dict) -> tuple[ScurveResults, float]:
    """One grid-scan S-curve run (defaults otherwise); returns (results section, wall seconds)."""
    data = tomllib.loads((CONFIGS / f"{name}.toml").read_text(encoding="utf-8"))
    data["sim"]["detector"]["noise"] = noise
    config = load_config_dict(data, name)
    label = f"{name}-{'noisy' if noise else 'clean'}"
    start = time.perf_counter()
    run_dir = run_single(
        "scurve",
        config,
        out,
        {"scan": "grid", **params},
        name=label,
        progress_mode="quiet",
        report=False,
    )
    seconds = time.perf_counter() - start
    stored = json.loads((run_dir / "results.json").read_text()).get(SECTION)
    if not isinstance(stored, dict) or "error" in stored:
        raise SystemExit(f"{label}: the S-curve analysis failed (see {run_dir}/results.json)")
    return ScurveResults.from_json(stored), seconds


def table(title: str, section: ScurveResults, paper: dict) -> str:
    head = (
        f"{'algorithm':14s} {'cmd rms x':>9s} {'cmd rms y':>9s} {'true rms x':>10s} "
        f"{'true rms y':>10s} {'random x':>8s} {'random y':>8s} {'true pv x':>9s} "
        f"{'true pv y':>9s} {'paper':>6s}"
    )
    lines = [title, head, "-" * len(head)]
    for name, cmd in section.algorithms.items():
        true = (section.truth or {})[name]
        ref = f"{paper[name]:.3f}" if name in paper else ""
        lines.append(
            f"{name:14s} {cmd.rms_x_px:9.4f} {cmd.rms_y_px:9.4f} {true.rms_x_px:10.4f} "
            f"{true.rms_y_px:10.4f} {true.random_x_px:8.4f} {true.random_y_px:8.4f} "
            f"{true.pv_x_px:9.4f} {true.pv_y_px:9.4f} {ref:>6s}"
        )
    return "\n".join(lines)


def summary(section: ScurveResults) -> dict:
    keys = ("rms_x_px", "rms_y_px", "random_x_px", "random_y_px", "pv_x_px", "pv_y_px")
    truth = section.truth or {}
    return {
        name: {
            "commanded": {k: round(getattr(cmd, k), 5) for k in keys},
            "truth": {k: round(getattr(truth[name], k), 5) for k in keys},
        }
        for name, cmd in section.algorithms.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="keep the runs here")
    parser.add_argument("--configs", default="sim-cao2019,sim-cao2019-lab")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        out = args.out or Path(scratch)
        result = {}
        for name in args.configs.split(","):
            noisy, t_noisy = run_scurve(name, True, out, {})
            model = noisy["noise_model"]
            fixed = {
                "read_noise_adu": model["read_noise_adu"],
                "gain_e_per_adu": model["gain_e_per_adu"],
            }
            clean, t_clean = run_scurve(name, False, out, fixed)
            paper = PAPER_PX.get(name, {})
            print(table(f"\n{name}, noise on ({t_noisy:.0f} s)", noisy, paper))
            print(table(f"\n{name}, noise off, noise model fixed ({t_clean:.0f} s)", clean, paper))
            result[name] = {
                "positions": noisy["positions"],
                "frames_per_position": noisy["frames_per_position"],
                "noise_model": model,
                "noisy": summary(noisy),
                "clean": summary(clean),
                "seconds": {"noisy": round(t_noisy, 1), "clean": round(t_clean, 1)},
                "paper": paper,
            }
    print(json.dumps({"bench": "scurve_procedure", "results": result}))


if __name__ == "__main__":
    main()
