"""A reduced simulated reference-psf run shared by the export and import tests (read only: the
tests write their copies elsewhere)."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.app.runner import run_single
from station.config import load_config

CAO = Path(__file__).resolve().parents[2] / "station" / "configs" / "sim-cao2019.toml"


@pytest.fixture(scope="session")
def reference_params() -> dict:
    return {"frames_per_position": 3, "dark_frames": 3, "window_px": 5}


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory, reference_params) -> Path:
    """The reduced reference-psf run of sim-cao2019 (18 steps)."""
    return run_single(
        "reference-psf",
        load_config(CAO),
        tmp_path_factory.mktemp("original"),
        reference_params,
        name="ref",
        progress_mode="quiet",
        report=False,
    )
