"""`station config check` on the shipped configs and on a broken one."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from station.app.bench_config import load_bench_config
from station.config import load_config
from station.configs import resolve_config_path, shipped_config, shipped_names
from station.errors import ConfigError

from .conftest import CAO, CONFIGS, station

SHIPPED = sorted(CONFIGS.glob("*.toml"))


def test_there_are_shipped_configs():
    assert {p.name for p in SHIPPED} >= {"sim-cao2019.toml", "sim-he2011.toml", "lab-template.toml"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_config_check_accepts_every_shipped_config_and_prints_its_hash(path):
    result = station("config", "check", path)
    assert result.exit_code == 0, result.output
    match = re.search(r"valid, config hash ([0-9a-f]{16})", result.output)
    assert match, result.output
    assert match.group(1) == load_bench_config(path).hash()
    assert "[sensor]" in result.output  # the resolved config follows


def test_config_check_lists_every_problem_and_exits_2(tmp_path):
    text = CAO.read_text()
    text = text.replace("pixel_pitch_um = 10.0", "pixel_pitch_um = -3")
    text = text.replace('mount = "detector"', 'mount = "sideways"')
    text = text.replace("seed = 2019", "seed = 2019\nbogus_key = 1")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    result = station("config", "check", bad)
    assert result.exit_code == 2
    assert "3 problem(s)" in result.stderr
    assert "sensor.pixel_pitch_um: must be > 0, got -3" in result.stderr
    assert "bench.mount" in result.stderr and "sideways" in result.stderr
    assert "sim.bogus_key: unknown key" in result.stderr
    assert "Traceback" not in result.output


def test_config_check_of_a_missing_file_exits_2(tmp_path):
    result = station("config", "check", tmp_path / "nothere.toml")
    assert result.exit_code == 2
    assert "no such file" in result.stderr


EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "dark_stability.py"
OWN_LIMITS = "[acceptance]\nscurve_rms_max_px = 0.01\ndark_drift_max_adu = 2.0\n"


def _with_acceptance(tmp_path, table: str):
    text = CAO.read_text()
    start = text.index("[acceptance]")
    end = text.find("\n[", start + 1)
    path = tmp_path / "own.toml"
    path.write_text(text[:start] + table + ("" if end < 0 else text[end:]))
    return path


def test_config_check_accepts_the_limits_an_operator_procedure_declares(tmp_path):
    own = _with_acceptance(tmp_path, OWN_LIMITS)
    result = station("config", "check", own, "--procedure", EXAMPLE)
    assert result.exit_code == 0, result.output
    assert "dark_drift_max_adu = 2.0" in result.output
    assert "scurve_rms_max_px = 0.01" in result.output


def test_config_check_refuses_an_operator_limit_without_its_procedure(tmp_path):
    own = _with_acceptance(tmp_path, OWN_LIMITS)
    result = station("config", "check", own)
    assert result.exit_code == 2
    assert "acceptance.dark_drift_max_adu: no installed procedure declares" in result.stderr
    assert "scurve_rms_max_px (scurve)" in result.stderr
    assert "Traceback" not in result.output


def test_config_check_with_the_procedure_still_refuses_an_unknown_limit(tmp_path):
    own = _with_acceptance(tmp_path, OWN_LIMITS + "dark_drift_max_um = 1.0\n")
    result = station("config", "check", own, "--procedure", EXAMPLE)
    assert result.exit_code == 2
    assert "1 problem(s)" in result.stderr
    assert "acceptance.dark_drift_max_um: no installed procedure declares" in result.stderr
    assert "dark_drift_max_adu (dark-stability)" in result.stderr
    assert "read_noise_max_adu (dark-stability)" in result.stderr


def test_config_check_procedure_must_be_a_python_file(tmp_path):
    result = station("config", "check", CAO, "--procedure", "scurve")
    assert result.exit_code == 2
    assert "--procedure scurve: give an operator's procedure FILE.py" in result.stderr


def test_station_run_takes_the_limits_of_the_procedure_file_it_runs(tmp_path):
    own = _with_acceptance(tmp_path, OWN_LIMITS)
    out = tmp_path / "runs"
    result = station("run", EXAMPLE, "--config", own, "--out", out, "--dry-run")
    assert result.exit_code == 0, result.output
    refused = station("run", "scurve", "--config", own, "--out", out, "--dry-run")
    assert refused.exit_code == 2
    assert "acceptance.dark_drift_max_adu: no installed procedure declares" in refused.stderr


def test_the_shipped_configs_are_package_data_beside_the_station_code():
    import station

    assert CONFIGS == Path(station.__file__).resolve().parent / "configs"
    assert {"sim-cao2019", "sim-he2011", "sim-lens-map"} <= set(shipped_names())
    assert (CONFIGS / "sim-lens-map.npz").is_file()  # the data file a shipped config reads


@pytest.mark.parametrize("spelling", ["sim-he2011", "sim-he2011.toml", "configs/sim-he2011.toml"])
def test_a_shipped_config_is_found_by_name_from_any_directory(spelling, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_config_path(spelling) == CONFIGS / "sim-he2011.toml"
    result = station("config", "check", spelling)
    assert result.exit_code == 0, result.output
    assert load_config(spelling).hash() == load_config(CONFIGS / "sim-he2011.toml").hash()


def test_a_file_of_the_operator_wins_over_a_shipped_config_of_the_same_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    own = tmp_path / "configs" / "sim-he2011.toml"
    own.parent.mkdir()
    own.write_text(CAO.read_text())
    assert resolve_config_path("configs/sim-he2011.toml") == Path("configs/sim-he2011.toml")
    assert load_config("configs/sim-he2011.toml").bench.mount == "detector"  # the Cao text


def test_a_shipped_map_file_resolves_beside_the_shipped_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config = load_config("sim-lens-map")
    assert Path(config.sim.geometry.distortion_map) == CONFIGS / "sim-lens-map.npz"


def test_an_unknown_name_lists_the_shipped_configs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = station("config", "check", "sim-nothere")
    assert result.exit_code == 2
    assert "no such file sim-nothere" in result.stderr and "sim-he2011" in result.stderr
    with pytest.raises(ConfigError, match="not a shipped config.*sim-cao2019"):
        shipped_config("sim-nothere")
    with pytest.raises(ConfigError, match="not a shipped config"):
        shipped_config("elsewhere/sim-he2011")  # a folder of its own is not the shipped one
