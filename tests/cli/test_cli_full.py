"""`station run full`: per-procedure `-p` values, a dry run that writes nothing, and a resume
that starts the missing sub-run with the parameters the full run was started with."""

from __future__ import annotations

import json
import shutil

from .conftest import CAO, runs_row, station


def test_full_dry_run_applies_params_per_procedure_and_writes_nothing(tmp_path):
    out = tmp_path / "runs"
    result = station("run", "full", "--config", CAO, "--out", out, "--dry-run",
                     "-p", "frames_per_position=2", "-p", "scurve.step_px=0.5",
                     "-p", "scurve.scan=grid")  # fmt: skip
    assert result.exit_code == 0, result.output
    # reference-psf: 1 locate + 20 dark + 16 x 2; scurve (external reference): 1 + 20 + 15 x 2
    assert "reference-psf: 18 steps, 53 frames" in result.output
    assert "scurve: 17 steps, 51 frames" in result.output
    assert not out.exists()
    for bad in ("nope=1", "distortion.grid_n=3"):
        result = station("run", "full", "--config", CAO, "--out", out, "--dry-run", "-p", bad)
        assert result.exit_code == 2, bad
        assert bad.split("=")[0] in result.stderr


def test_full_resume_starts_the_missing_sub_run_with_the_stored_params(tmp_path):
    out = tmp_path / "runs"
    result = station(
        "run", "full", "--config", CAO, "--out", out, "--name", "f",
        "-p", "frames_per_position=2", "-p", "dark_frames=2",
        "-p", "reference.frames_per_position=2", "-p", "scurve.step_px=0.5",
        "-p", "scurve.scan=grid", "-p", "algorithms=cog",
        "--progress", "quiet", "--no-report",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    parent = out / "f"
    assert f"run directory: {parent}" in result.output
    first = json.loads((parent / "02-scurve" / "results.json").read_text())
    shutil.rmtree(parent / "02-scurve")  # as if the full run had stopped before the S-curve

    result = station("run", "full", "--resume", parent, "--progress", "quiet", "--no-report")
    assert result.exit_code == 0, result.output
    listing = station("runs", parent).output
    assert runs_row(listing, "01-reference-psf")[2:5] == ["reference-psf", "success", "18"]
    assert runs_row(listing, "02-scurve")[2:5] == ["scurve", "success", "17"]
    params = json.loads((parent / "02-scurve" / "run.json").read_text())["params"]
    assert params["step_px"]["value"] == 0.5 and params["algorithms"]["value"] == ["cog"]
    assert params["scan"]["value"] == "grid"
    assert params["reference.run"]["value"] == str((parent / "01-reference-psf").resolve())
    # same stored reference, same seeds: the re-made S-curve has the same results
    again = json.loads((parent / "02-scurve" / "results.json").read_text())
    assert again["scurve"]["algorithms"] == first["scurve"]["algorithms"]

    other = tmp_path / "other.toml"
    other.write_text(CAO.read_text().replace("seed = 2019", "seed = 7"))
    result = station("run", "full", "--resume", parent, "--config", other)
    assert result.exit_code == 1 and "another config" in result.stderr


def test_full_group_keys_reach_the_reference_sub_run(tmp_path):
    """`-p reference.frames_per_position=3`: the S-curve's reference group, and the reference-psf
    sub-run it takes its reference from (`reference.run`); its own key wins over the group's."""
    out = tmp_path / "runs"
    result = station("run", "full", "--config", CAO, "--out", out, "--dry-run",
                     "-p", "reference.frames_per_position=3", "-p", "scurve.step_px=0.5",
                     "-p", "scurve.scan=grid")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "reference-psf: 18 steps, 69 frames" in result.output  # 1 + 20 dark + 16 x 3
    result = station("run", "full", "--config", CAO, "--out", out, "--dry-run",
                     "-p", "reference.frames_per_position=3",
                     "-p", "reference_psf.frames_per_position=2", "-p", "scurve.step_px=0.5",
                     "-p", "scurve.scan=grid")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "reference-psf: 18 steps, 53 frames" in result.output  # 1 + 20 dark + 16 x 2
    assert not out.exists()
