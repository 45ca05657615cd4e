"""Distortion-map procedure and camera-model calibration (He et al. 2011, and past it).

Sensor mount: the stage's rotations set the field angle of the collimated star, so each
control point has a known reference direction (up to the unknown mounting misalignment,
fitted jointly). The plan:

1. locate the star at the field centre with one full frame, take a dark;
2. a reference ePSF grid there (small sub-pixel rotations), for the default centroid; past the
   paper, optionally more reference grids at `reference.field_points` field points (at
   `reference.field_radius` of the half field) for a field-dependent reference library;
3. the field grid (default 21 x 21 over the field minus a margin; also `rings`, `random`),
   each point read through a small window around the spot predicted by the nominal model,
   corrected on the fly by an affine fit of the points already measured (no full frames);
4. roll steps about the boresight at a few field radii: each star traces a circle whose
   centre is the image of the stage's roll axis (principal point by the rotation method).

The analysis centroids every point, fits every camera model with held-out points, runs the
paper's classic LMS/EKF (raw points) and the distortion-first chain, and writes
`calibration.json`. An externally measured mounting attitude (``-p mounting_prior`` or the
config's `[mounting]`) enters the joint fit as a prior: without it the principal point is
reported as not identified (docs/results.md, "What is identified").
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

from procedures.base import Group, Param, Procedure
from procedures.bench_protocol import Bench
from procedures.centroiding import algorithm_problems
from procedures.noise_rule import gain_param, read_noise_param
from procedures.reference_psf import ReferenceGrid, ReferencePsf
from station.analysis.coverage import Quantity
from station.report.signoff import ARCSEC_PER_RAD, UM_PER_MM, Extracted, LimitSpec

from . import calibration_file, certificate_rows, report
from .analysis import analyze_distortion
from .plan import distortion_plan
from .results import DistortionResults, Truth, finite

DEFAULT_ALGORITHM = "epsf_model"


def _focal_error(section: dict[str, Any]) -> Extracted:
    r = DistortionResults.from_json(section)
    truth_mm = finite(r.truth.focal_mm) if r.truth else None
    if truth_mm is None:
        yield "focal length error vs truth", math.nan, "needs the simulator's truth (not recorded)"
        return
    focal_mm = finite(r.focal_mm)
    error_um = None if focal_mm is None else abs(focal_mm - truth_mm) * UM_PER_MM
    yield "focal length error vs truth", error_um, f"truth {truth_mm:.6f} mm"


def _holdout_rms(section: dict[str, Any]) -> Extracted:
    yield "hold-out residual RMS", finite(DistortionResults.from_json(section).holdout_rms_px), ""


def _angular_distance(section: dict[str, Any]) -> Extracted:
    rad = finite(DistortionResults.from_json(section).angular_distance_calibrated_rad)
    yield "angular-distance deviation", None if rad is None else rad * ARCSEC_PER_RAD, ""


def scored_quantities(section: dict[str, Any]) -> list[Quantity]:
    """The truth-scored quantities of a study.

    Parameters
    ----------
    section : dict
        A ``distortion`` results section with the simulator's truth.

    Returns
    -------
    list of Quantity
        Focal length (error um) and principal point x, y (error px), each with the run's
        stated combined standard uncertainty u_c (the budgets', as the report states it; not
        the fit's sigma).
    """
    r = DistortionResults.from_json(section)
    truth = r.truth or Truth()
    ex, ey = truth.principal_point_error_px
    sx, sy = r.principal_point_uncertainty_px
    return [
        Quantity("focal_length", "um", truth.focal_error_um, r.focal_uncertainty_mm * UM_PER_MM),
        Quantity("principal_point_x", "px", ex, sx),
        Quantity("principal_point_y", "px", ey, sy),
    ]


class FieldReferenceGrid(ReferenceGrid):
    """The reference grid, and the extra grids across the field (``reference.field_points``)."""

    field_points = Param(
        0, choices=(0, 4, 8), help="extra reference grids across the field (0: centre only)"
    )
    field_radius = Param(
        0.7, minimum=0.1, maximum=0.95, help="field radius of those grids, fraction of half size"
    )
    field_mode = Param(
        "interpolate",
        choices=("interpolate", "nearest"),
        stage="analysis",
        help="field references: interpolate the pupil model across the field, or nearest",
    )


class Distortion(Procedure):
    """Distortion map, principal point, focal length and camera models (He et al. 2011)."""

    name = "distortion"
    title = "Distortion map and camera-model calibration"
    roles = {**ReferencePsf.roles, "field": (), "roll": ("ring",)}
    report_arrays = ("distortion",)
    mounts: ClassVar[tuple[str, ...]] = ("sensor",)
    calibrates = True  # its calibration.json is what a sky check scores
    report_section = staticmethod(report.distortion_section)
    summary_figures = staticmethod(certificate_rows.distortion_figures)
    study_scored = staticmethod(scored_quantities)
    # what `station compare` reads from calibration.json (`station.compare.CalibrationFigures`)
    calibration_figures = staticmethod(calibration_file.calibration_figures)
    acceptance_limits = {
        "focal_error_max_um": LimitSpec("um", _focal_error),
        "holdout_rms_max_px": LimitSpec("px", _holdout_rms),
        "angular_distance_max_arcsec": LimitSpec("arcsec", _angular_distance),
    }

    grid_n = Param(21, minimum=3, maximum=101, help="points per side (grid) or rings")
    layout = Param("grid", choices=("grid", "rings", "random"), help="control-point layout")
    margin = Param(0.08, minimum=0.0, maximum=0.5, help="field margin, fraction of half size")
    frames_per_point = Param(20, minimum=1, maximum=10000, unit="frames")
    window_px = Param(
        5, minimum=3, maximum=15, unit="px", stage="analysis", help="centroid window size"
    )
    readout_px = Param(31, minimum=9, maximum=255, unit="px", help="readout window size")
    algorithm = Param(
        DEFAULT_ALGORITHM, check=algorithm_problems, stage="analysis", help="centroid algorithm"
    )
    model = Param("auto", stage="analysis", help="camera model, or auto (best held-out RMS)")
    roll_radii_px = Param(
        (300.0, 600.0, 900.0), minimum=0.0, unit="px", help="field radii of the roll circles"
    )
    roll_span_deg = Param(
        25.0,
        minimum=1.0,
        maximum=180.0,
        unit="deg",
        help="half span of the roll about the boresight",
    )
    roll_steps = Param(11, minimum=0, maximum=361, help="roll positions per circle (0: none)")
    reference = Group(FieldReferenceGrid, help="the reference grid(s), or reference.run to use one")
    dark_frames = Param(20, minimum=1, maximum=10000, unit="frames")
    seed = Param(0, minimum=0, help="seed of the random layout")
    read_noise_adu = read_noise_param()
    gain_e_per_adu = gain_param("field")
    mounting_prior = Param(
        "",
        stage="analysis",
        help="measured mounting attitude 'u,v,w;sigma_arcsec' (deg; arcsec, e.g. theodolite on "
        "the alignment cube), a prior of the joint fit; overrides [mounting]; empty: none",
    )

    def plan(self, bench: Bench):
        return distortion_plan(self, bench)

    def analyze(self, run) -> dict[str, Any]:
        return analyze_distortion(self, run)
