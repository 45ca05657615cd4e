"""Runs written before the parameter groups (tests/data/params_v1: run.json and full.json made
by the parent commit of the change, old names and comma-string lists) are read through the one
mapping (`procedures.renamed_params`) by `station analyze`, `report`, `export` and `--resume`;
old names given now are refused with the new key."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from procedures.registry import PROCEDURES
from station.files import atomic_write_text

from .conftest import CAO, HE, station

DATA = Path(__file__).resolve().parents[1] / "data" / "params_v1"
# the reduced S-curve the stored scurve.run.json describes (a 3 x 5 grid scan, 2 frames, a
# 2 x 2 reference grid of 2 frames), under today's names
SCURVE_NOW = {
    "scan": "grid",
    "step_px": "0.5",
    "frames_per_position": "2",
    "dark_frames": "2",
    "reference.frames_per_position": "2",
    "reference.steps_per_pixel": "2",
    "algorithms": "cog,gauss",
}


def _old_params(name: str) -> dict:
    return json.loads((DATA / f"{name}.run.json").read_text())["params"]


def test_old_scurve_params_are_read_through_the_mapping():
    stored = _old_params("scurve")
    assert "reference_frames" in stored and stored["algorithms"]["value"] == "cog,gauss"
    proc = PROCEDURES["scurve"].from_param_values(stored)
    assert proc.reference.frames_per_position == 2 and proc.reference.steps_per_pixel == 2
    assert proc.reference.window_px == 7 and proc.reference.run == ""
    assert proc.reference.registration == "auto"
    assert proc.algorithms == ("cog", "gauss")
    assert proc.param_values()["algorithms"]["value"] == ["cog", "gauss"]


def test_old_distortion_params_are_read_through_the_mapping():
    proc = PROCEDURES["distortion"].from_param_values(_old_params("distortion"))
    assert proc.reference.frames_per_position == 3 and proc.reference.window_px == 7
    assert proc.reference.field_points == 0 and proc.reference.field_mode == "interpolate"
    assert proc.reference.registration == "auto"  # not stored: its default, what it used
    assert proc.roll_radii_px == (100.0, 180.0)


@pytest.mark.parametrize(
    ("procedure", "given", "new_key"),
    [
        ("scurve", "reference_frames=2", "reference.frames_per_position"),
        ("scurve", "reference_window_px=7", "reference.window_px"),
        ("scurve", "steps_per_pixel=2", "reference.steps_per_pixel"),
        ("scurve", "reference=runs/psf", "reference.run"),
        ("scurve", "registration=pupil", "reference.registration"),
        ("distortion", "reference_field_points=4", "reference.field_points"),
        ("distortion", "reference_frames=3", "reference.frames_per_position"),
    ],
)
def test_an_old_name_on_the_command_line_is_refused_naming_the_new_key(
    tmp_path, procedure, given, new_key
):
    config = CAO if procedure == "scurve" else HE
    out = tmp_path / "runs"
    result = station("run", procedure, "--config", config, "--out", out, "--dry-run", "-p", given)
    assert result.exit_code == 2, result.output
    old = given.partition("=")[0]
    assert f"{old}: renamed to {new_key} " in result.stderr
    assert f"write {new_key}=VALUE" in result.stderr
    assert "Traceback" not in result.output
    assert not out.exists()


@pytest.mark.parametrize(
    ("param", "message"),
    [
        ("reference_frames=2", "reference_frames: renamed to reference.frames_per_position"),
        ("scurve.reference_frames=2", "reference_frames: renamed to reference.frames_per_position"),
        ("reference=runs/psf", "reference: renamed to reference.run"),
    ],
)
def test_an_old_name_in_a_full_run_is_refused_naming_the_new_key(tmp_path, param, message):
    out = tmp_path / "runs"
    result = station("run", "full", "--config", CAO, "--out", out, "--dry-run", "-p", param)
    assert result.exit_code == 2, result.output
    assert message in result.stderr
    assert not out.exists()


def test_an_old_full_json_is_resumed_with_todays_names():
    stored = json.loads((DATA / "full.json").read_text())["overrides"]["scurve"]
    mapped = PROCEDURES["scurve"].current_names(stored)
    assert mapped["reference.frames_per_position"] == "2" and "reference_frames" not in mapped
    PROCEDURES["scurve"](**mapped)  # accepted as it is


@pytest.fixture(scope="module")
def old_format_run(tmp_path_factory) -> tuple[Path, Path]:
    """(a reduced S-curve run made now, the same run with the header of the old format: the
    stored params of tests/data/params_v1/scurve.run.json, old names and comma lists)."""
    out = tmp_path_factory.mktemp("old-format")
    args = [arg for key, value in SCURVE_NOW.items() for arg in ("-p", f"{key}={value}")]
    result = station(
        "run", "scurve", "--config", CAO, "--out", out, "--name", "now", *args,
        "--progress", "quiet", "--no-report",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    now = out / "now"
    old = out / "old"
    shutil.copytree(now, old)
    header = json.loads((old / "run.json").read_text())
    header["params"] = _old_params("scurve")
    atomic_write_text(old / "run.json", json.dumps(header, indent=2))  # recorded in the index
    return now, old


def test_the_old_header_describes_the_same_run(old_format_run):
    now, old = old_format_run
    cls = PROCEDURES["scurve"]
    stored_now = json.loads((now / "run.json").read_text())["params"]
    stored_old = json.loads((old / "run.json").read_text())["params"]
    assert cls.from_param_values(stored_old).values() == cls.from_param_values(stored_now).values()


def test_analyze_report_and_export_read_an_old_format_run(old_format_run, tmp_path):
    now, original = old_format_run
    old = tmp_path / "old"
    shutil.copytree(original, old)
    result = station("analyze", old, "--no-report")
    assert result.exit_code == 0, result.output
    expected = json.loads((now / "results.json").read_text())["scurve"]
    assert json.loads((old / "results.json").read_text())["scurve"] == expected
    result = station("analyze", old, "--no-report", "-p", "algorithms=cog")  # an override
    assert result.exit_code == 0, result.output
    section = json.loads((old / "results.json").read_text())["scurve"]
    assert section["analysis_overrides"] == {
        "algorithms": {"value": ["cog"], "run_value": ["cog", "gauss"]}
    }
    assert set(section["algorithms"]) == {"cog"}
    result = station("report", old)
    assert result.exit_code == 0, result.output
    assert (old / "report" / "index.html").stat().st_size > 0
    result = station("export", old, "--format", "hdf5", "--out", tmp_path / "old.h5")
    assert result.exit_code == 0, result.output
    restored = tmp_path / "restored"
    result = station("import", "--hdf5", tmp_path / "old.h5", "--out", restored, "--no-report")
    assert result.exit_code == 0, result.output
    assert station("analyze", restored, "--no-report").exit_code == 0
    assert json.loads((restored / "results.json").read_text())["scurve"] == expected
