"""Distortion-map procedure and camera-model calibration (He et al. 2011, and past it).

Sensor mount: the stage's rotations set the field angle of the collimated star, so each
control point has a known reference direction (up to the unknown mounting misalignment,
fitted jointly). The plan:

1. locate the star at the field centre with one full frame, take a dark;
2. a reference ePSF grid there (small sub-pixel rotations), for the default centroid; past the
   paper, optionally more reference grids at `reference_field_points` field points (at
   `reference_field_radius` of the half field) for a field-dependent reference library;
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

from dataclasses import replace
from typing import Any

import numpy as np

from procedures.base import Group, Param, Procedure
from procedures.centroiding import algorithm_problems
from procedures.reference_psf import ReferencePsf, readout_window, reference_plan
from procedures.reference_psf.params import ReferenceGrid
from procedures.steps import Acquire
from station.analysis import geometry
from station.analysis.coverage import Quantity
from station.analysis.linear_solve import solve_least_squares
from station.analysis.windows import locate_star
from station.errors import AnalysisError, ConfigError
from station.report import sections, summary
from station.report.signoff import (
    ANGULAR_DISTANCE_LIMIT,
    FOCAL_ERROR_LIMIT,
    HOLDOUT_RMS_LIMIT,
)

DEFAULT_ALGORITHM = "epsf_model"


def field_points(layout: str, n: int, width: int, height: int, margin: float, seed: int = 0):
    """Target pixels (x, y) [k, 2] of a layout over the field minus `margin` (fraction)."""
    cx, cy = (width - 1) / 2, (height - 1) / 2
    hx, hy = (1 - margin) * (width - 1) / 2, (1 - margin) * (height - 1) / 2
    if layout == "grid":
        gx, gy = np.meshgrid(np.linspace(-hx, hx, n), np.linspace(-hy, hy, n))
        return np.column_stack([cx + gx.ravel(), cy + gy.ravel()])
    if layout == "rings":
        points = [[cx, cy]]
        for r in np.linspace(0, 1, n)[1:]:
            k = max(6, int(round(2 * np.pi * r * n / 2)))
            a = np.linspace(0, 2 * np.pi, k, endpoint=False)
            points += np.column_stack([cx + r * hx * np.cos(a), cy + r * hy * np.sin(a)]).tolist()
        return np.array(points)
    rng = np.random.default_rng(seed)
    return np.column_stack([cx + rng.uniform(-hx, hx, n * n), cy + rng.uniform(-hy, hy, n * n)])


def reference_field_pixels(count: int, radius: float, width: int, height: int) -> np.ndarray:
    """Pixels (x, y) [count, 2] of the field-reference grids: `count` (4 or 8) points at
    `radius` of the half field, on the axes first (x, y, -x, -y), then on the diagonals."""
    cx, cy = (width - 1) / 2, (height - 1) / 2
    hx, hy = radius * (width - 1) / 2, radius * (height - 1) / 2
    angles = np.radians([0, 90, 180, 270, 45, 135, 225, 315][:count])
    return np.column_stack([cx + hx * np.cos(angles), cy + hy * np.sin(angles)])


def _tagged(plan, **meta):
    """Forward the steps of sub-plan `plan`, adding `meta` to each; returns its value."""
    try:
        step = next(plan)
        while True:
            record = yield replace(step, meta={**step.meta, **meta})
            step = plan.send(record)
    except StopIteration as stop:
        return stop.value


_TRACK = "the tracker's affine map of nominal to measured star positions"
_TRACK_ADVICE = "measure points off the line of the first ones"


class _Tracker:
    """Predicts where the star lands from the points measured so far (affine correction)."""

    def __init__(self) -> None:
        self.nominal: list[tuple[float, float]] = []
        self.measured: list[tuple[float, float]] = []

    def add(self, nominal, measured) -> None:
        self.nominal.append(tuple(nominal))
        self.measured.append(tuple(measured))

    def predict(self, nominal) -> tuple[float, float]:
        if len(self.nominal) < 6:
            if not self.nominal:
                return tuple(nominal)
            offset = np.mean(np.subtract(self.measured, self.nominal), axis=0)
            return tuple(np.add(nominal, offset))
        nominal_px = np.array(self.nominal)
        measured_px = np.array(self.measured)
        a = np.column_stack([np.ones(len(nominal_px)), nominal_px])
        row = np.array([1.0, *nominal])
        try:
            coef = solve_least_squares(a, measured_px, _TRACK, _TRACK_ADVICE).coef
            return tuple(row @ coef)
        except AnalysisError:
            # the points so far lie on a line (e.g. the first row): the affine part across it
            # is not determined, so only the offset and the scale along the line are fitted to
            # what the nominal mapping leaves, which holds across the line
            keep = [0] + [1 + k for k in range(2) if np.ptp(nominal_px[:, k]) > 0]
            try:
                coef = solve_least_squares(
                    a[:, keep], measured_px - nominal_px, _TRACK, _TRACK_ADVICE
                ).coef
            except AnalysisError:
                coef = np.zeros((len(keep), 2))
                coef[0] = np.mean(measured_px - nominal_px, axis=0)
            return tuple(np.asarray(nominal, float) + row[keep] @ coef)


def scored_quantities(section: dict[str, Any]) -> list[Quantity]:
    """Focal length and principal point, each with the run's stated combined standard
    uncertainty u_c (the budgets', as the report states it; not the fit's sigma)."""
    truth = section["truth"]
    ex, ey = truth["principal_point_error_px"]
    sx, sy = section["principal_point_uncertainty_px"]
    return [
        Quantity(
            "focal_length", "um", truth["focal_error_um"], section["focal_uncertainty_mm"] * 1e3
        ),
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
    report_section = staticmethod(sections.distortion)
    summary_figures = staticmethod(summary.distortion_figures)
    study_scored = staticmethod(scored_quantities)
    acceptance_limits = {
        "focal_error_max_um": FOCAL_ERROR_LIMIT,
        "holdout_rms_max_px": HOLDOUT_RMS_LIMIT,
        "angular_distance_max_arcsec": ANGULAR_DISTANCE_LIMIT,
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
    read_noise_adu = Param(
        0.0,
        minimum=0.0,
        unit="ADU",
        stage="analysis",
        help="fixed read noise (e.g. EMVA 1288); 0: from the dark",
    )
    gain_e_per_adu = Param(
        0.0,
        minimum=0.0,
        unit="e-/ADU",
        stage="analysis",
        help="fixed conversion gain; 0: from the field frames",
    )
    mounting_prior = Param(
        "",
        stage="analysis",
        help="measured mounting attitude 'u,v,w;sigma_arcsec' (deg; arcsec, e.g. theodolite on "
        "the alignment cube), a prior of the joint fit; overrides [mounting]; empty: none",
    )

    def plan(self, bench):
        if bench.mount != "sensor":
            raise ConfigError(
                [
                    f"bench.mount: the distortion procedure needs the sensor mount, "
                    f"got {bench.mount!r}"
                ],
                "procedure distortion",
                hint='Mount the whole star sensor on the stage and set bench.mount = "sensor".',
            )
        camera = bench.camera
        centre = bench.nominal_principal_point_px()
        base = {"X": 0.0, "Y": 0.0, "Z": 0.0, **bench.pose_for_pixel(*centre)}
        roi, star = yield from reference_plan(
            bench,
            base,
            self.reference.steps_per_pixel,
            self.reference.frames_per_position,
            self.dark_frames,
            self.reference.window_px,
            label_prefix="reference ",
            grid=not self.reference.run,
        )
        field_refs = reference_field_pixels(
            self.reference.field_points,
            self.reference.field_radius,
            camera.width_px,
            camera.height_px,
        )
        for k, (x, y) in enumerate(field_refs):
            yield from _tagged(
                reference_plan(
                    bench,
                    {"X": 0.0, "Y": 0.0, "Z": 0.0, **bench.pose_for_pixel(x, y)},
                    self.reference.steps_per_pixel,
                    self.reference.frames_per_position,
                    self.dark_frames,
                    self.reference.window_px,
                    label_prefix=f"reference {k + 1} ",
                ),
                field_reference=k + 1,
            )
        tracker = _Tracker()
        tracker.add(centre, star)
        targets = field_points(
            self.layout, self.grid_n, camera.width_px, camera.height_px, self.margin, self.seed
        )
        for k, (x, y) in enumerate(targets):
            pose = {"X": 0.0, "Y": 0.0, "Z": 0.0, **bench.pose_for_pixel(x, y)}
            record = yield self._point(
                bench,
                tracker,
                f"field {k}",
                pose,
                (x, y),
                {"role": "field", "point": k, "target_px": [x, y]},
            )
            _track(tracker, (x, y), record)
        radii = list(self.roll_radii_px)
        rolls = np.linspace(-self.roll_span_deg, self.roll_span_deg, self.roll_steps)
        for ring, radius in enumerate(radii if self.roll_steps else []):
            target = (centre[0] + radius, centre[1])
            tilt = bench.pose_for_pixel(*target)
            for k, roll in enumerate(rolls):
                u, v, w = geometry.body_roll_pose(tilt["U"], tilt["V"], float(roll))
                pose = {"X": 0.0, "Y": 0.0, "Z": 0.0, "U": u, "V": v, "W": w}
                nominal = bench.predicted_pixel(pose)
                record = yield self._point(
                    bench,
                    tracker,
                    f"roll {ring},{k}",
                    pose,
                    nominal,
                    {
                        "role": "roll",
                        "ring": ring,
                        "roll_deg": float(roll),
                        "target_px": list(nominal),
                    },
                )
                _track(tracker, nominal, record)

    def _point(self, bench, tracker, label, pose, nominal, meta) -> Acquire:
        x, y = tracker.predict(nominal)
        roi = readout_window(bench, x, y, self.readout_px)
        return Acquire(label, pose=pose, frames=self.frames_per_point, roi=roi, meta=meta)

    def analyze(self, run) -> dict[str, Any]:
        from procedures.distortion.analysis import analyze_distortion

        return analyze_distortion(self, run)


def _track(tracker: _Tracker, nominal, record) -> None:
    """Feed the tracker with where the star really was (skipped in dry runs)."""
    if record is None:
        return
    try:
        col, row = locate_star(record.frames[0])
    except Exception:  # noqa: BLE001 - a missed point is reported by the analysis
        return
    tracker.add(nominal, (record.roi.col0 + col, record.roi.row0 + row))
