"""An operator's own procedure: detector dark level and read noise over repeated darks.

This one file is all it takes; no station code changes. Run it like a built-in one, with the
same safety, run file, progress and report:

    station run examples/dark_stability.py --config sim-cao2019 --out runs [-p blocks=3]

import recorded darks into a run (poses CSV with `role` = `dark`, docs/import.md), re-analyse a
run, or rewrite its report, naming the file again (a run is data and never names code to run):

    station import --frames F --poses F/poses.csv --config C --out R \
        --procedure examples/dark_stability.py
    station analyze R --procedure examples/dark_stability.py
    station report R --procedure examples/dark_stability.py

A procedure is a class with typed parameters (`Param`: default, unit, limits, help; set with
`-p NAME=VALUE`), a `plan` that yields acquisition steps (`Acquire`: move, expose, grab, stored
as one step), and an `analyze` that computes results from the stored run alone. It declares
itself once, on the class: the step `roles` its analysis reads (checked by `station import`),
the `report_section` that shows its results, the `acceptance_limits` a config's ``[acceptance]`` may
set for it (checked by `station config check C --procedure examples/dark_stability.py`, and by
`station run` of this file), and the `study_scored` quantities with their stated uncertainties,
as the built-in procedures declare them (procedures/sky/__init__.py,
procedures/scurve/__init__.py; docs/architecture.md, "Writing your own procedure"):

    [acceptance]
    dark_drift_max_adu = 2.0
    read_noise_max_adu = 5.0
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from procedures.base import Param, Procedure
from procedures.bench_protocol import Bench
from procedures.steps import Acquire
from station.analysis.coverage import Quantity
from station.report.html import Note, Section, Table
from station.report.signoff import Extracted, LimitSpec, as_float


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


def _dark_drift(section: dict[str, Any]) -> Extracted:
    """The `dark_drift_max_adu` limit's value: the spread of the block dark levels (ADU)."""
    yield "dark drift (max - min block level)", as_float(section.get("dark_drift_adu")), ""


def _read_noise(section: dict[str, Any]) -> Extracted:
    """The `read_noise_max_adu` limit's values: each block's read noise (ADU)."""
    for block, noise in enumerate(section.get("read_noise_adu", [])):
        yield f"read noise, block {block}", as_float(noise), ""


def scored_quantities(section: dict[str, Any]) -> list[Quantity]:
    """The mean read noise (ADU) with its standard error from the blocks' scatter. The run records
    no truth of it, so a study scores it against its mean over the trials ("study mean")."""
    return [
        Quantity(
            "read_noise_adu",
            "ADU",
            None,
            section["read_noise_standard_error_adu"],
            section["read_noise_mean_adu"],
            truth="study mean",
        )
    ]


class DarkStability(Procedure):
    """Repeated darks with the shutter closed: bias drift and read noise per block."""

    name = "dark-stability"
    title = "Dark level and read noise stability"
    roles = {"dark": ()}  # every step is a dark; no step metadata needed
    report_section = staticmethod(dark_section)
    acceptance_limits = {
        "dark_drift_max_adu": LimitSpec("ADU", _dark_drift),
        "read_noise_max_adu": LimitSpec("ADU", _read_noise),
    }
    study_scored = staticmethod(scored_quantities)

    blocks = Param(5, minimum=2, maximum=1000, help="number of dark blocks (a drift needs two)")
    frames_per_block = Param(10, minimum=2, maximum=1000, unit="frames")
    window_px = Param(32, minimum=4, maximum=512, unit="px", help="readout window size")

    def plan(self, bench: Bench):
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
        spread = float(np.std(noise, ddof=1))  # blocks >= 2
        return {
            "dark_level_adu": levels,
            "read_noise_adu": noise,
            "dark_drift_adu": float(max(levels) - min(levels)),
            "read_noise_mean_adu": float(np.mean(noise)),
            "read_noise_standard_error_adu": spread / math.sqrt(len(noise)),
        }
