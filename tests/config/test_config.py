"""Bench config: shipped files load, bad input gives one ConfigError listing every problem."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from station.config import load_config, load_config_dict, load_config_text
from station.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
SHIPPED = sorted(CONFIGS.glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_configs_load_and_round_trip(path: Path) -> None:
    config = load_config(path)
    again = load_config_text(config.to_toml(), "resolved")
    assert again == config
    assert again.hash() == config.hash()


def test_he2011_config_holds_the_papers_sensor() -> None:
    config = load_config(CONFIGS / "sim-he2011.toml")
    fov_x, fov_y = config.sensor.field_of_view_deg
    assert fov_x == pytest.approx(17.0, abs=0.01) and fov_y == pytest.approx(17.0, abs=0.01)
    assert config.sim.geometry.principal_offset_px == (3.5, 2.0)
    assert config.sim.geometry.distortion.k1 == 2.0e-5
    assert config.bench.mount == "sensor"


def test_every_problem_is_listed_with_its_key_path() -> None:
    text = (CONFIGS / "sim-cao2019.toml").read_text()
    text = text.replace("pixel_pitch_um = 10.0", "pixel_pitch_um = -3")
    text = text.replace('mount = "detector"', 'mount = "table"\nspeed = 3')
    with pytest.raises(ConfigError) as info:
        load_config_text(text, "bad.toml")
    problems = info.value.problems
    assert "sensor.pixel_pitch_um: must be > 0, got -3" in problems
    assert any(p.startswith("bench.mount:") and "'table'" in p for p in problems)
    assert any(p.startswith("bench.speed: unknown key") for p in problems)
    assert len(problems) == 3
    assert "bad.toml" in str(info.value)


def test_missing_section_and_missing_file() -> None:
    data = tomllib.loads((CONFIGS / "sim-cao2019.toml").read_text())
    del data["sensor"]
    with pytest.raises(ConfigError, match="sensor: missing required key"):
        load_config_dict(data)
    with pytest.raises(ConfigError, match="no such file"):
        load_config(CONFIGS / "does-not-exist.toml")


def test_sim_devices_need_sim_truth() -> None:
    data = tomllib.loads((CONFIGS / "sim-cao2019.toml").read_text())
    del data["sim"]
    with pytest.raises(ConfigError, match=r"add a \[sim\] section"):
        load_config_dict(data)


def test_real_stage_needs_a_port() -> None:
    data = tomllib.loads((CONFIGS / "lab-template.toml").read_text())
    del data["stage"]["port"]
    with pytest.raises(ConfigError, match="stage: .*needs port"):
        load_config_dict(data)


# ---------------------------------------------------------------- property tests

BASE = tomllib.loads((CONFIGS / "sim-he2011.toml").read_text())
BASE_TEXT = (CONFIGS / "sim-he2011.toml").read_text()

junk = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.lists(st.integers(), max_size=4),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
)


def _paths(tree, prefix=()):
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield (*prefix, key)
            yield from _paths(value, (*prefix, key))


ALL_PATHS = list(_paths(BASE))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    edits=st.lists(
        st.tuples(
            st.sampled_from(ALL_PATHS), st.sampled_from(["delete", "replace", "extra"]), junk
        ),
        min_size=1,
        max_size=4,
    )
)
def test_mangled_configs_raise_only_config_error(edits) -> None:
    data = copy.deepcopy(BASE)
    for path, action, value in edits:
        parent = data
        for key in path[:-1]:
            parent = parent.get(key) if isinstance(parent, dict) else None
        if not isinstance(parent, dict):
            continue
        if action == "delete":
            parent.pop(path[-1], None)
        elif action == "replace":
            parent[path[-1]] = value
        else:
            parent[f"{path[-1]}_extra"] = value
    try:
        load_config_dict(data)
    except ConfigError as error:
        assert error.problems and all(isinstance(p, str) and ":" in p for p in error.problems)


@settings(max_examples=300, deadline=None)
@given(
    cut=st.integers(min_value=0, max_value=len(BASE_TEXT)),
    length=st.integers(min_value=0, max_value=40),
    insert=st.text(max_size=10),
)
def test_mangled_toml_text_raises_only_config_error(cut: int, length: int, insert: str) -> None:
    text = BASE_TEXT[:cut] + insert + BASE_TEXT[cut + length :]
    try:
        load_config_text(text)
    except ConfigError as error:
        assert error.problems
