"""`station config check` on the shipped configs and on a broken one."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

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
    assert match.group(1) == load_config(path).hash()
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
