"""`station demo --quick` and the named presets it shares with the tests
(`station/app/presets.py`); the demo itself runs in CI from the wheel (`make test-wheel`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from procedures.registry import FULL_RUN_ORDER
from station.app import demo
from station.app.presets import DEMO, PRESETS, QUICK, cli_args, full_run_overrides, preset
from station.app.runner import check_params, procedure_class
from station.errors import ConfigError

from .conftest import station

NAMED = [(proc, name) for proc, names in PRESETS.items() for name in names]


@pytest.mark.parametrize(("procedure", "name"), NAMED, ids=[f"{p}:{n}" for p, n in NAMED])
def test_every_preset_is_a_valid_parameter_set_of_its_procedure(procedure, name):
    proc = procedure_class(procedure)(**preset(procedure, name))
    check_params(proc)  # algorithm names; no reference run is named
    values = proc.param_values()
    for key, value in PRESETS[procedure][name].items():
        assert values[key]["value"] == value, key


def test_a_preset_is_a_copy_with_the_overrides_on_top():
    values = preset("reference-psf", "tiny", dark_frames=5)
    assert values == {"frames_per_position": 2, "dark_frames": 5}
    values["frames_per_position"] = 99
    assert PRESETS["reference-psf"]["tiny"]["frames_per_position"] == 2


def test_an_unknown_preset_is_a_config_error_naming_the_presets():
    with pytest.raises(ConfigError, match="no preset 'huge'.*tiny"):
        preset("reference-psf", "huge")


def test_cli_args_spell_a_preset_as_station_run_options():
    assert cli_args({"grid_n": 5, "model": "brown"}, prefix="distortion.") == [
        "-p", "distortion.grid_n=5", "-p", "distortion.model=brown",
    ]  # fmt: skip


def test_the_demo_keeps_its_phase_scan_and_quick_takes_the_reduced_presets():
    cao, he = FULL_RUN_ORDER["detector"], FULL_RUN_ORDER["sensor"]
    assert full_run_overrides(DEMO, cao) == {
        "scurve": {"phase_pixels": 2, "frames_per_position": 5}
    }
    assert full_run_overrides(DEMO, he) == {}
    quick = full_run_overrides(QUICK, cao) | full_run_overrides(QUICK, he)
    assert set(quick) == set(cao) | set(he)  # every procedure of both full runs is reduced
    assert quick["reference-psf"] == preset("reference-psf", "tiny")


def test_station_demo_quick_runs_the_full_runs_on_the_quick_presets(tmp_path, monkeypatch):
    calls: list[tuple[str, dict]] = []
    sky: list[int] = []

    def run_full(config, out_dir, *, name, overrides, **_):
        calls.append((name, overrides))
        (out_dir / name / "report").mkdir(parents=True)
        (out_dir / name / "report" / "index.html").write_text("<html></html>")
        return out_dir / name

    monkeypatch.setattr(demo, "run_full", run_full)
    monkeypatch.setattr(demo, "run_demo_sky_check", lambda out, cal, frames: sky.append(frames))
    monkeypatch.setattr("station.report.pdf.write_report_pdfs", lambda reports: [])
    result = station("demo", "--quick", "--out", tmp_path / "q", "--progress", "quiet")
    assert result.exit_code == 0, result.output
    assert [name for name, _ in calls] == ["sim-cao2019", "sim-he2011"]
    assert calls[0][1] == full_run_overrides(QUICK, FULL_RUN_ORDER["detector"])
    assert calls[1][1] == full_run_overrides(QUICK, FULL_RUN_ORDER["sensor"])
    assert sky == [demo.QUICK_SKY_FRAMES]
    assert Path(tmp_path / "q" / "index.html").is_file()
