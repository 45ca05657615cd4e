"""An operator's own procedure: detector dark level and read noise over repeated darks.

This one file is all it takes; no station code changes. Run it like a built-in one, with the
same safety, run file, progress and report:

    station run examples/dark_stability.py --config sim-cao2019 --out runs

import recorded darks into a run (poses CSV with `role` = `dark`, docs/import.md), re-analyse a
run, or rewrite its report, naming the file again (a run is data and never names code to run):

    station import --frames F --poses F/poses.csv --config C --out R \
        --procedure examples/dark_stability.py
    station analyze R --procedure examples/dark_stability.py
    station report R --procedure examples/dark_stability.py

A procedure is a class with typed parameters (`Param`: default, unit, limits, help), a `plan`
that yields acquisition steps (`Acquire`: move, expose, grab, stored as one step), and an
`analyze` that computes results from the stored run alone. It declares itself once, on the
class: the step `roles` its analysis reads (checked by `station import`) and the
`report_section` that shows its results.
"""

from __future__ import annotations

import numpy as np

from procedures.base import Param, Procedure
from procedures.steps import Acquire
from station.report.html import Note, Section, Table


def dark_section(run, prefix: str, content) -> None:
    """Report section: dark level and read noise per block (ADU), and the drift."""
    raw = run.results["dark-stability"]
    title = f"Dark stability — {run.title}"
    if not isinstance(raw, dict) or "error" in raw:
        error = raw.get("error") if isinstance(raw, dict) else "not a JSON object"
        content.sections.append(Section(title, [Note(f"analysis failed: {error}", "error")]))
        return
    levels, noise = raw.get("dark_level_adu", []), raw.get("read_noise_adu", [])
    rows = [[k, level, n] for k, (level, n) in enumerate(zip(levels, noise, strict=False))]
    blocks = [
        Table(["block", "dark level [ADU]", "read noise [ADU]"], rows, "per block of darks"),
        Table(["quantity", "value"], [["dark drift [ADU]", raw.get("dark_drift_adu")]]),
    ]
    content.sections.append(Section(title, blocks, f"{prefix}dark_stability"))


class DarkStability(Procedure):
    """Repeated darks with the shutter closed: bias drift and read noise per block."""

    name = "dark-stability"
    title = "Dark level and read noise stability"
    roles = {"dark": ()}  # every step is a dark; no step metadata needed
    report_section = staticmethod(dark_section)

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
                meta={"role": "dark"},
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
