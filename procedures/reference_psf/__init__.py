"""Reference-PSF procedure: the M x M sub-pixel image grid and the reference ePSF.

Cao et al. 2019, eq. 4: the spot is moved over the detector in an M x M grid of steps
1/M px (offsets -0.5, -0.5 + 1/M, ..., covering one pixel), N frames are averaged at each
position, a dark (shutter closed) is subtracted, and the M x M images are interleaved
into one reference sampled every 1/M px. Past the paper, the actual offset and flux of
each image are estimated from the data (stage errors and lamp drift are real), and the
reference's spectrum tells whether M was enough.

Offset registration: with the pupil model (`epsf_model.register_with_pupil_model`) when that
model's fit to the grid reaches the noise of the grid images (chi2 per degree of freedom at
most `CHI2_TOLERANCE` above 1, or 4 sigma of the chi2 distribution if larger), otherwise
model-free (`epsf_register.register_grid_offsets`, the stage's stated accuracy as the prior,
or a prior width estimated from the data when it is not stated).
This rule (``registration = auto``) is the default of every procedure that builds a reference;
``-p registration=pupil`` keeps the pupil model and flags a fit that misses the noise.
The noise is the stated one (`read_noise_adu`, `gain_e_per_adu` > 0: a noise-free simulated
bench has none to estimate) or else estimated from the dark and grid frames; with none, the
model-free method is used.

Relative fluxes of the grid images: the collimator's recorded read-back intensity (a steady
lamp where none is recorded), for both methods; fitting a flux per image against the pupil model
traded it with the spot's position on a small spot over a low fill factor (sim-cao2019-lab:
a 1.5 % spread on a steady lamp, chi2/dof 1.38 where the noise alone gives about 1).

Sign convention: grid node (i, j) commands a spot displacement on the detector of
``(dx, dy) = (-0.5 + i/M, -0.5 + j/M)`` px; the bench turns it into a stage move (detector
mount: a translation through `stage.axes`; sensor mount: a small rotation).
"""

from __future__ import annotations

from typing import Any, ClassVar

from procedures.base import Param, Procedure
from procedures.bench_protocol import Bench
from procedures.noise_rule import gain_param, read_noise_param

from . import report
from .analysis import (
    CHI2_TOLERANCE,
    GridInputs,
    analyze_reference,
    grid_inputs,
    grid_noise,
    grid_relative_flux,
    load_reference,
    reference_from_grid,
    reference_from_steps,
    register_offsets,
    stage_prior_px,
)
from .params import ReferenceGrid
from .plan import grid_pose, home_pose, readout_window, reference_plan, subpixel_grid

__all__ = [
    "CHI2_TOLERANCE",
    "GridInputs",
    "grid_inputs",
    "reference_from_grid",
    "ReferenceGrid",
    "ReferencePsf",
    "grid_noise",
    "grid_pose",
    "grid_relative_flux",
    "home_pose",
    "load_reference",
    "readout_window",
    "reference_from_steps",
    "reference_plan",
    "register_offsets",
    "stage_prior_px",
    "subpixel_grid",
]


class ReferencePsf(Procedure):
    """Reference ePSF from an M x M sub-pixel grid (Cao et al. 2019, eq. 4)."""

    name = "reference-psf"
    title = "Reference ePSF (M x M sub-pixel grid)"
    roles = {"locate": (), "dark": (), "grid": ("spot_offset_px", "star_px")}
    report_arrays = ("reference_epsf",)
    mounts: ClassVar[tuple[str, ...]] = ("detector", "sensor")
    report_section = staticmethod(report.reference_psf_section)
    summary_figures = staticmethod(report.reference_figures)

    # the reference grid's parameters (`params.ReferenceGrid`), under their own names: this
    # procedure is the grid
    steps_per_pixel = ReferenceGrid.steps_per_pixel
    frames_per_position = ReferenceGrid.frames_per_position
    dark_frames = Param(
        20, minimum=1, maximum=10000, unit="frames", help="frames of the dark (shutter closed)"
    )
    window_px = ReferenceGrid.window_px
    registration = ReferenceGrid.registration
    read_noise_adu = read_noise_param()
    gain_e_per_adu = gain_param("grid")

    def plan(self, bench: Bench):
        yield from reference_plan(
            bench,
            home_pose(bench, None, None),
            self.steps_per_pixel,
            self.frames_per_position,
            self.dark_frames,
            self.window_px,
        )

    def analyze(self, run) -> dict[str, Any]:
        return analyze_reference(self, run)
