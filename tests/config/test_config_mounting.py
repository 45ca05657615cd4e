"""The operator-side [mounting] section: an externally measured mounting attitude."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from station.config import load_config_dict
from station.errors import ConfigError

CONFIG = Path(__file__).resolve().parents[2] / "station" / "configs" / "sim-he2011.toml"


def _data() -> dict:
    return tomllib.loads(CONFIG.read_text())


def test_mounting_section_is_optional_and_read():
    assert load_config_dict(_data()).mounting is None
    data = _data()
    data["mounting"] = {"attitude_deg": [0.05, -0.03, 0.2], "uncertainty_arcsec": 5}
    mounting = load_config_dict(data).mounting
    assert mounting.attitude_deg == (0.05, -0.03, 0.2) and mounting.uncertainty_arcsec == 5.0


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"attitude_deg": [0.05, -0.03, 0.2]}, "uncertainty_arcsec: missing required key"),
        ({"attitude_deg": [0.05, -0.03], "uncertainty_arcsec": 5}, "mounting.attitude_deg"),
        ({"attitude_deg": [0, 0, 0], "uncertainty_arcsec": 0}, "must be > 0"),
        ({"attitude_deg": [0, 0, 0], "uncertainty_arcsec": 5, "sigma": 1}, "unknown key"),
    ],
)
def test_bad_mounting_sections_are_refused(section, message):
    data = _data()
    data["mounting"] = section
    with pytest.raises(ConfigError, match=message):
        load_config_dict(data)
