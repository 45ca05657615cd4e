"""The shipped example of an operator's own procedure runs like a built-in one, and one file is
all it takes: an imported run, its report section and `station analyze` without station code."""

import csv
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from station.app.bench_config import load_bench_config
from station.app.cli import main
from station.app.frame_export import export_run_frames
from station.app.runner import reanalyze, run_single
from station.errors import ConfigError
from station.runfile import Run

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "dark_stability.py"


def _station(*args) -> str:
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


# the example's own limits, beside a built-in one (scurve: N/A on a dark-stability run)
OWN_LIMITS = {"scurve_rms_max_px": 0.01, "dark_drift_max_adu": 2.0, "read_noise_max_adu": 3.2}


@pytest.fixture(scope="module")
def darks(tmp_path_factory) -> Path:
    text = (ROOT / "station" / "configs" / "sim-cao2019.toml").read_text()
    start = text.index("[acceptance]")
    end = text.find("\n[", start + 1)
    table = "[acceptance]\n" + "".join(f"{key} = {value}\n" for key, value in OWN_LIMITS.items())
    path = tmp_path_factory.mktemp("config") / "darks.toml"
    path.write_text(text[:start] + table + ("" if end < 0 else text[end:]))
    config = load_bench_config(path, EXAMPLE)
    assert config.acceptance == OWN_LIMITS
    return run_single(
        str(EXAMPLE),
        config,
        tmp_path_factory.mktemp("run"),
        {"blocks": 3, "frames_per_block": 4},
        name="darks",
        progress_mode="quiet",
        report=True,
    )


def test_example_procedure_runs_with_run_file_and_results(darks):
    run = Run.open(darks)
    assert run.status() == "success" and run.n_steps == 3
    section = json.loads((darks / "results.json").read_text())["dark-stability"]
    # simulated detector: bias 100 ADU, read noise 5 e- at 2 e-/ADU -> 2.5 ADU
    assert all(abs(level - 100.0) < 2.0 for level in section["dark_level_adu"])
    assert all(2.0 < n < 3.2 for n in section["read_noise_adu"])
    html = (darks / "report" / "index.html").read_text(encoding="utf-8")
    assert "Dark stability — " in html  # the example's own report section
    assert "other results sections (not plotted)" not in html
    # re-analysis needs the procedure file named again (a run never names code to run)
    with pytest.raises(ConfigError, match="unknown"):
        reanalyze(darks, report=False)
    again = reanalyze(darks, report=False, procedure_file=str(EXAMPLE))
    assert again["dark_level_adu"] == section["dark_level_adu"]


def test_the_examples_declared_limits_are_checked_in_its_sign_off(darks):
    summary = json.loads((darks / "report" / "summary.json").read_text())
    checks = {(c["key"], c["name"]): c for c in summary["checks"]}
    drift = checks["dark_drift_max_adu", "dark drift (max - min block level)"]
    section = json.loads((darks / "results.json").read_text())["dark-stability"]
    assert drift["value"] == pytest.approx(section["dark_drift_adu"], rel=1e-12)
    assert drift["verdict"] == ("PASS" if section["dark_drift_adu"] <= 2.0 else "FAIL")
    noise = [c for c in summary["checks"] if c["key"] == "read_noise_max_adu"]
    assert [c["verdict"] for c in noise] == ["PASS"] * 3  # 2.0 < read noise < 3.2 ADU (above)
    assert checks["scurve_rms_max_px", "scurve_rms_max_px"]["verdict"] == "N/A"  # named by its key
    assert not any(c["verdict"] == "UNKNOWN" for c in summary["checks"])


def test_the_examples_study_quantity_states_the_block_scatter(darks):
    from procedures.loader import load_procedure_file

    section = json.loads((darks / "results.json").read_text())["dark-stability"]
    (quantity,) = load_procedure_file(EXAMPLE).study_scored(section)
    noise = section["read_noise_adu"]
    assert quantity.truth == "study mean" and quantity.error is None
    assert quantity.value == pytest.approx(sum(noise) / len(noise), rel=1e-12)
    assert 0.0 < quantity.sigma < max(noise) - min(noise) + 1e-12


def test_imported_darks_get_a_run_a_report_section_and_analyze(darks, tmp_path):
    frames = tmp_path / "frames"
    poses = export_run_frames(darks, frames, file_format="tiff")
    out = tmp_path / "imported"
    _station(
        *("import", "--frames", frames, "--poses", poses, "--config", frames / "config.toml"),
        *("--out", out, "--procedure", EXAMPLE, "-p", "blocks=3", "-p", "frames_per_block=4"),
    )
    imported = Run.open(out)
    assert imported.status() == "success" and imported.n_steps == 3
    for step, source in zip(imported.steps(), Run.open(darks).steps(), strict=True):
        # the shutter state comes from the role, the lamp monitor from the exported column
        assert step.collimator == {
            "shutter_open": False,
            "intensity": source.collimator["intensity"],
        }
    original = json.loads((darks / "results.json").read_text())["dark-stability"]
    section = json.loads((out / "results.json").read_text())["dark-stability"]
    assert section == original  # same frames, same numbers
    assert "Dark stability — " in (out / "report" / "index.html").read_text(encoding="utf-8")

    (out / "results.json").unlink()
    (out / "report" / "index.html").unlink()
    _station("analyze", out, "--procedure", EXAMPLE)
    assert json.loads((out / "results.json").read_text())["dark-stability"] == original
    assert "Dark stability — " in (out / "report" / "index.html").read_text(encoding="utf-8")
    (out / "report" / "index.html").unlink()
    _station("report", out, "--procedure", EXAMPLE)
    assert "Dark stability — " in (out / "report" / "index.html").read_text(encoding="utf-8")


def test_import_refuses_a_role_the_example_does_not_declare(darks, tmp_path):
    frames = tmp_path / "frames"
    poses = export_run_frames(darks, frames)
    rows = list(csv.DictReader(poses.open()))
    for row in rows:
        if row["label"] == "dark 0":
            row["role"] = "grid"
    with poses.open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    result = CliRunner().invoke(
        main,
        [
            *("import", "--frames", str(frames), "--poses", str(poses)),
            *("--config", str(frames / "config.toml"), "--out", str(tmp_path / "x")),
            *("--procedure", str(EXAMPLE)),
        ],
    )
    assert result.exit_code != 0
    assert "role 'grid' is not one the dark-stability analysis knows; use one of dark" in (
        result.output
    )
    assert not (tmp_path / "x").exists()
