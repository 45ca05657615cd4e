"""Constants of the shipped benches for tests, read from the shipped configs (not restated)."""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from station.config import load_config
from station.configs import shipped_config

_HE = load_config(shipped_config("sim-he2011"))  # He et al. 2011 wide-field sensor
HE_PITCH_UM = _HE.sensor.pixel_pitch_um
HE_WIDTH_PX = _HE.sensor.width_px
HE_HEIGHT_PX = _HE.sensor.height_px
HE_FOCAL_MM = _HE.sensor.focal_length_mm  # nominal (design) focal length
# the simulated lens: eq. 8 distortion terms (dimensionless, about the principal point in mm),
# principal point offset from the array centre, mounting misalignment (U, V, W)
HE_DISTORTION = _HE.sim.geometry.distortion.model_dump()
HE_PRINCIPAL_OFFSET_PX = _HE.sim.geometry.principal_offset_px
HE_MISALIGNMENT_DEG = _HE.sim.geometry.mounting_misalignment_deg


# `sim_run(..., config_edits=NOISE_OFF)`: a shipped bench with the detector noise off
NOISE_OFF: dict[str, Any] = {"sim": {"detector": {"noise": False}}}


def noise_free_scurve(
    sim_run: Callable[..., Path], params: dict[str, Any]
) -> tuple[Path, dict, dict]:
    """The shared finished S-curve run (`sim_run`, read only) of sim-cao2019 with the detector
    noise off and `params`: (run directory, its ``scurve`` section, the bench's TOML data as
    run). The section must hold no error."""
    data = tomllib.loads(shipped_config("sim-cao2019").read_text(encoding="utf-8"))
    data["sim"]["detector"]["noise"] = False
    run_dir = sim_run("sim-cao2019", "scurve", config_edits=NOISE_OFF, **params)
    section = json.loads((run_dir / "results.json").read_text())["scurve"]
    assert "error" not in section, section
    return run_dir, section, data
