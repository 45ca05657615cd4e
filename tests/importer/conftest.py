"""A reduced simulated reference-psf run shared by the export and import tests (read only: the
tests write their copies elsewhere)."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.app.presets import preset


@pytest.fixture(scope="session")
def reference_params() -> dict:
    return preset("reference-psf", "small")


@pytest.fixture(scope="session")
def reference_run(sim_run) -> Path:
    """The reduced reference-psf run of sim-cao2019 (18 steps), shared by the session."""
    return sim_run("sim-cao2019", "reference-psf", "small")
