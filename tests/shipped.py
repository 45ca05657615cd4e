"""Constants of the shipped benches for tests, read from the shipped configs (not restated)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from station.config import load_config, load_config_dict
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


def noise_free_scurve(out: Path, params: dict[str, Any], name: str) -> tuple[Path, dict, dict]:
    """A finished S-curve run of sim-cao2019 with the detector noise off, its `params`, written
    under `out` quietly and without a report: (run directory, its ``scurve`` section, the bench's
    TOML data as run). The section must hold no error."""
    from station.app.runner import run_single

    data = tomllib.loads(shipped_config("sim-cao2019").read_text(encoding="utf-8"))
    data["sim"]["detector"]["noise"] = False
    config = load_config_dict(data, "sim-cao2019")
    run_dir = run_single(
        "scurve", config, out, params, name=name, progress_mode="quiet", report=False
    )
    section = json.loads((run_dir / "results.json").read_text())["scurve"]
    assert "error" not in section, section
    return run_dir, section, data
