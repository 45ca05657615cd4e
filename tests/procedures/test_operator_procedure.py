"""The shipped example of an operator's own procedure runs like a built-in one."""

import json
from pathlib import Path

from procedures.runner import run_single
from station.config import load_config
from station.runfile import Run

ROOT = Path(__file__).resolve().parents[2]


def test_example_procedure_runs_with_run_file_and_results(tmp_path):
    config = load_config(ROOT / "configs" / "sim-cao2019.toml")
    run_dir = run_single(
        str(ROOT / "examples" / "dark_stability.py"),
        config,
        tmp_path,
        {"blocks": 3, "frames_per_block": 4},
        name="darks",
        progress_mode="quiet",
        report=True,
    )
    run = Run.open(run_dir)
    assert run.status() == "success" and run.n_steps == 3
    section = json.loads((run_dir / "results.json").read_text())["dark-stability"]
    # simulated detector: bias 100 ADU, read noise 5 e- at 2 e-/ADU -> 2.5 ADU
    assert all(abs(level - 100.0) < 2.0 for level in section["dark_level_adu"])
    assert all(2.0 < n < 3.2 for n in section["read_noise_adu"])
    assert (run_dir / "report" / "index.html").is_file()
