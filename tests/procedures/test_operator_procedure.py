"""The shipped example of an operator's own procedure runs like a built-in one."""

import json
from pathlib import Path

import pytest

from station.app.runner import reanalyze, run_single
from station.config import load_config
from station.errors import ConfigError
from station.runfile import Run

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "dark_stability.py"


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
    # re-analysis needs the procedure file named again (a run never names code to run)
    with pytest.raises(ConfigError, match="unknown"):
        reanalyze(run_dir, report=False)
    again = reanalyze(run_dir, report=False, procedure_file=str(EXAMPLE))
    assert again["dark_level_adu"] == section["dark_level_adu"]
