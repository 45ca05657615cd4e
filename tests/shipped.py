"""Constants of the shipped benches for tests, read from the shipped configs (not restated)."""

from __future__ import annotations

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
