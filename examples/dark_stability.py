"""An operator's own procedure: detector dark level and read noise over repeated darks.

Run it like a built-in one, with the same safety, run file, progress and report:

    station run examples/dark_stability.py --config configs/sim-cao2019.toml --out runs

A procedure is a class with typed parameters (`Param`: default, unit, limits, help), a `plan`
that yields acquisition steps (`Acquire`: move, expose, grab, stored as one step), and an
`analyze` that computes results from the stored run alone.
"""

from __future__ import annotations

import numpy as np

from procedures.base import Param, Procedure
from procedures.steps import Acquire


class DarkStability(Procedure):
    """Repeated darks with the shutter closed: bias drift and read noise per block."""

    name = "dark-stability"
    title = "Dark level and read noise stability"

    blocks = Param(5, minimum=1, maximum=1000, help="number of dark blocks")
    frames_per_block = Param(10, minimum=2, maximum=1000, unit="frames")
    window_px = Param(32, minimum=4, maximum=512, unit="px", help="readout window size")

    def plan(self, bench):
        from station.devices import Roi

        camera = bench.camera
        size = min(self.window_px, camera.width_px, camera.height_px)
        roi = Roi((camera.width_px - size) // 2, (camera.height_px - size) // 2, size, size)
        for block in range(self.blocks):
            # pose=None: the stage does not move; shutter closed: a dark.
            yield Acquire(
                f"dark {block}",
                pose=None,
                frames=self.frames_per_block,
                shutter_open=False,
                roi=roi,
                meta={"block": block},
            )

    def analyze(self, run) -> dict:
        levels, noise = [], []
        for step in run.steps():
            frames = step.frames.astype(float)
            levels.append(float(frames.mean()))
            noise.append(float(np.median(frames.std(axis=0, ddof=1))))
        return {
            "dark_level_adu": levels,
            "read_noise_adu": noise,
            "dark_drift_adu": float(max(levels) - min(levels)),
        }
