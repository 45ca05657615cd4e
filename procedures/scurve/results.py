"""The results section ``scurve``: the one contract the report, the sign-off, a study and a
comparison read."""

from __future__ import annotations

# Cao et al. 2019, systematic S-curve RMS in px: simulation at defocus 0.6 lambda (the run
# records it as ``paper``), and the lab experiment with 3.75 um pixels.
CAO_SIMULATION_PX = {"cog": 0.040, "resampling": 0.006}
CAO_LAB_PX = {"cog": 0.148, "cog+sine": 0.024, "resampling": 0.008}
