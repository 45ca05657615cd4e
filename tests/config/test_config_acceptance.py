"""`[acceptance]`: checked against the limits the installed procedures declare."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from procedures.registry import BUILT_IN, acceptance_keys
from station.app.bench_config import load_bench_config
from station.config import check_acceptance, load_config_dict, load_config_text
from station.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
SHIPPED = sorted(CONFIGS.glob("*.toml"))
HE = CONFIGS / "sim-he2011.toml"


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_names_only_declared_limits_with_its_values(path: Path) -> None:
    config = load_bench_config(path)
    written = tomllib.loads(path.read_text()).get("acceptance", {})
    assert config.acceptance == written
    assert set(config.acceptance) <= set(acceptance_keys())


def test_the_keys_are_those_the_built_in_procedures_declare() -> None:
    declared = {key for cls in BUILT_IN for key in cls.acceptance_limits}
    assert set(acceptance_keys()) == declared
    assert acceptance_keys()["holdout_rms_max_px"] == ("distortion",)
    assert acceptance_keys()["sky_residual_rms_max_arcsec"] == ("sky",)


def test_an_undeclared_key_is_refused_naming_the_known_keys_and_their_procedures(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(HE.read_text().replace("[acceptance]", "[acceptance]\nscurve_rms_max_mm = 1.0"))
    with pytest.raises(ConfigError) as info:
        load_bench_config(bad)
    (problem,) = info.value.problems
    assert problem.startswith("acceptance.scurve_rms_max_mm: no installed procedure declares")
    assert "scurve_rms_max_px (scurve)" in problem
    assert "holdout_rms_max_px (distortion)" in problem
    assert "sky_calibrated_over_self_max (sky)" in problem


def test_a_limit_must_still_be_positive() -> None:
    text = HE.read_text().replace("holdout_rms_max_px = 0.05", "holdout_rms_max_px = -1")
    with pytest.raises(ConfigError, match=r"acceptance.holdout_rms_max_px: must be > 0"):
        load_config_text(text, "neg.toml", acceptance_keys=acceptance_keys())


def test_the_table_comes_back_in_declared_order_whatever_the_files_order() -> None:
    data = tomllib.loads(HE.read_text())
    data["acceptance"] = dict(reversed(list(data["acceptance"].items())))
    plain = load_config_dict(data)
    assert list(plain.acceptance) == list(data["acceptance"])  # the core takes it as written
    checked = check_acceptance(plain, acceptance_keys())
    assert list(checked.acceptance) == [k for k in acceptance_keys() if k in data["acceptance"]]
    assert checked.acceptance == plain.acceptance
    assert checked.hash() == load_bench_config(HE).hash()


def test_a_stored_config_is_read_back_without_the_check() -> None:
    """Runs are data: a config stored with a limit no procedure declares today still loads."""
    data = tomllib.loads(HE.read_text())
    data["acceptance"]["retired_limit_px"] = 0.5
    assert load_config_dict(data).acceptance["retired_limit_px"] == 0.5
    with pytest.raises(ConfigError, match="retired_limit_px"):
        load_config_dict(data, acceptance_keys=acceptance_keys())
