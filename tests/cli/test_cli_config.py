"""`station config check` on the shipped configs and on a broken one."""

from __future__ import annotations

import re

import pytest

from station.app.bench_config import load_bench_config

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
