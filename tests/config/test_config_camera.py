"""The [camera] keys of the pylon backend and its use on the simulated bench."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from station.config import load_config_dict
from station.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"


def _config(camera: dict, **sections: dict):
    data = tomllib.loads((CONFIGS / "sim-cao2019.toml").read_text())
    data["camera"] = camera
    data.update(sections)
    return load_config_dict(data, "test.toml")


def test_pylon_keys_with_their_defaults():
    config = _config({"backend": "pylon", "serial": "40123456"})
    camera = config.camera
    assert (camera.serial, camera.user_name, camera.pixel_format) == ("40123456", None, None)
    assert camera.grab_timeout_s == 1.0
    assert config.renders_through_pylon and not config.is_simulated
    assert _config({"backend": "pylon", "pixel_format": "Mono16"}).camera.pixel_format == "Mono16"


@pytest.mark.parametrize(
    ("camera", "problem"),
    [
        ({"backend": "pylon", "serial": "1", "user_name": "left"}, "serial or user_name"),
        ({"backend": "pylon", "pixel_format": "Mono8"}, "camera.pixel_format"),
        ({"backend": "pylon", "grab_timeout_s": 0}, "camera.grab_timeout_s"),
        ({"backend": "pylon", "pixel_format": "Mono12"}, "grabs Mono16"),
    ],
)
def test_bad_pylon_keys_are_config_errors(camera, problem):
    with pytest.raises(ConfigError, match=problem):
        _config(camera)


def test_pylon_on_a_half_simulated_bench_is_refused():
    collimator = {"backend": "modbus", "host": "127.0.0.1"}
    with pytest.raises(ConfigError, match="needs both the simulated stage and collimator"):
        _config({"backend": "pylon"}, collimator=collimator)
