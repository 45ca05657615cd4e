"""`station check`: every device answers on the simulated bench; a dead device is named."""

from __future__ import annotations

import time

import pytest

from sim_backend.world import SimWorld
from station.config import load_config

from .conftest import CAO, CONFIGS, closed_port, station


def test_check_of_the_simulated_bench_prints_every_device():
    result = station("check", "--config", CAO)
    assert result.exit_code == 0, result.output
    rows = {line.split("│")[1].strip() for line in result.output.splitlines() if "│" in line}
    assert {"stage", "collimator", "camera"} <= rows
    assert "C-887 (simulated)" in result.output or "C-887" in result.output
    # `station check` only looks: it does not reference (home) the stage
    assert "referenced=False" in result.output
    assert "all devices answered" in result.output


def _lab_config(tmp_path, stage_port: int, collimator_port: int) -> str:
    """The lab template pointed at 127.0.0.1 ports, with a frame-replay camera (empty folder)."""
    frames = tmp_path / "frames"
    frames.mkdir(exist_ok=True)
    text = (CONFIGS / "lab-template.toml").read_text()
    replacements = {
        'port = "/dev/ttyUSB0"': f'port = "socket://127.0.0.1:{stage_port}"',
        "timeout_s = 2.0": "timeout_s = 0.5",
        'host = "192.0.2.20"\nport = 502': f'host = "127.0.0.1"\nport = {collimator_port}',
        "timeout_s = 1.0": "timeout_s = 0.3",
        'backend = "opencv"\nindex = 0': f'backend = "files"\ndirectory = "{frames}"',
    }
    for old, new in replacements.items():
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / "lab.toml"
    path.write_text(text)
    load_config(path)  # a legal config: only the devices are missing
    return str(path)


def test_check_names_the_stage_when_its_port_is_closed(tmp_path):
    config = _lab_config(tmp_path, closed_port(), closed_port())
    started = time.monotonic()
    result = station("check", "--config", config)
    assert time.monotonic() - started < 10
    assert result.exit_code == 1
    assert result.stderr.startswith("error: stage:")
    assert "127.0.0.1" in result.stderr
    assert "Traceback" not in result.output


@pytest.fixture
def emulators_tcp():
    """The stage (GCS) and collimator (Modbus) emulators on 127.0.0.1, stopped after the test."""
    world = SimWorld(load_config(CAO))
    stage_port = world.stage.serve_tcp(0)
    collimator_port = world.collimator.serve_tcp(0)
    yield stage_port, collimator_port
    world.stop()


def test_check_names_the_collimator_when_only_it_is_missing(tmp_path, emulators_tcp):
    stage_port, _ = emulators_tcp
    config = _lab_config(tmp_path, stage_port, closed_port())
    started = time.monotonic()
    result = station("check", "--config", config)
    assert time.monotonic() - started < 10
    assert result.exit_code == 1
    assert result.stderr.startswith("error: collimator:"), result.stderr
    assert "Traceback" not in result.output


def test_check_names_the_camera_when_its_frame_folder_is_empty(tmp_path, emulators_tcp):
    config = _lab_config(tmp_path, *emulators_tcp)
    result = station("check", "--config", config)
    assert result.exit_code == 1
    assert "error: camera:" in result.stderr, result.stderr
    assert "frames/manifest.csv not found" in result.stderr, result.stderr
    assert "Traceback" not in result.output
