"""The reference grid's parameters: one `ParamGroup`, declared once.

The reference-psf procedure is the grid, so it takes these parameters under their own names
(``frames_per_position``); the S-curve and the distortion map take the group under the prefix
``reference`` (``reference.frames_per_position``, ``self.reference.frames_per_position``), with
``reference.run``: a finished reference-psf run to use instead of building the grid. Runs
written before the group stored them under names of their own (``reference_frames``, ...):
`procedures.renamed_params` maps them.
"""

from __future__ import annotations

from procedures.base import Param, ParamGroup
from station.errors import RunFileError
from station.runfile import Run


def reference_run_problems(path: str) -> list[str]:
    """What is wrong with `path` as a reference run (empty: fine, or no path given)."""
    if not path:
        return []
    try:
        Run.open(path).load_array("reference_epsf")
    except RunFileError as error:
        return [
            f"{error} (give a finished reference-psf run, or leave it empty to build the "
            "reference in this run)"
        ]
    return []


class ReferenceGrid(ParamGroup):
    """The M x M sub-pixel grid of the reference ePSF (Cao et al. 2019, eq. 4): what
    `reference_plan` acquires and `reference_from_steps` builds the reference from. The dark
    beside it is the procedure's own (``dark_frames``: a run with an external reference takes
    one too)."""

    run = Param(
        "",
        run_of="reference-psf",
        preflight=reference_run_problems,
        help="reference-psf run directory to use; empty: build the grid in this run",
    )
    steps_per_pixel = Param(4, minimum=2, maximum=16, help="M: grid steps per pixel")
    frames_per_position = Param(
        20, minimum=1, maximum=10000, unit="frames", help="frames averaged at each grid position"
    )
    window_px = Param(
        7, minimum=3, maximum=31, unit="px", help="reference window size (sizes the readout)"
    )
    registration = Param(
        "auto",
        choices=("pupil", "auto"),
        stage="analysis",
        help="grid offsets: auto (the pupil model only where its fit reaches the noise, else "
        "model-free against the grid's own interpolant; the rule of every procedure) or pupil "
        "(registered with the pupil model always; its fit against the noise is recorded and "
        "flagged)",
    )
