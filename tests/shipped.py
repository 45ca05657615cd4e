"""Constants of the shipped benches for tests, read from the shipped configs (not restated)."""

from __future__ import annotations

from station.config import load_config
from station.configs import shipped_config

HE_SENSOR = load_config(shipped_config("sim-he2011")).sensor  # He et al. 2011 wide-field sensor
HE_PITCH_UM = HE_SENSOR.pixel_pitch_um
HE_WIDTH_PX = HE_SENSOR.width_px
HE_HEIGHT_PX = HE_SENSOR.height_px
HE_FOCAL_MM = HE_SENSOR.focal_length_mm  # nominal (design) focal length
