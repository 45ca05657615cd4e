"""Session fixtures of the sky-check tests: one reduced distortion calibration of the small
sky bench (configs/sim-sky-small.toml: 9 x 9 points x 3 frames, Gaussian centroids, no rolls),
four simulated sky frames of it, and one `station sky` run on them with the truth, shared by
every test that reads them. The solver database is cached in the session's tmp folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.app.runner import run_single
from station.app.sky_frames import write_sky_frames
from station.config import load_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SKY_CONFIG = CONFIGS / "sim-sky-small.toml"
CALIBRATION_PARAMS = {
    "grid_n": 9,
    "frames_per_point": 3,
    "reference.frames_per_position": 3,
    "dark_frames": 3,
    "roll_steps": 0,
    "algorithm": "gauss",
}
SKY_IMAGES = 4


@pytest.fixture(scope="session")
def db_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("tetra3rs-cache")


@pytest.fixture(scope="session")
def sky_calibration(tmp_path_factory) -> Path:
    """A finished reduced distortion run of the small sky bench."""
    out = tmp_path_factory.mktemp("sky-calibration")
    return run_single(
        "distortion",
        load_config(SKY_CONFIG),
        out,
        CALIBRATION_PARAMS,
        name="calibration",
        progress_mode="quiet",
        report=False,
    )


@pytest.fixture(scope="session")
def sky_frames(tmp_path_factory) -> Path:
    """Four simulated sky frames (and the config's darks) of the small sky bench."""
    out = tmp_path_factory.mktemp("sky-frames") / "frames"
    write_sky_frames(load_config(SKY_CONFIG), SKY_IMAGES, out)
    return out
