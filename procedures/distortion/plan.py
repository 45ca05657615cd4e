"""The distortion procedure's plan (sensor mount): centre reference, field references, the
field grid read through tracked windows, and the roll circles (`procedures.distortion`)."""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import replace
from typing import Any

import numpy as np

from procedures.bench_protocol import Bench
from procedures.reference_psf import readout_window, reference_plan
from procedures.steps import Acquire, Step, StepRecord
from station.analysis import geometry
from station.analysis.linear_solve import solve_least_squares
from station.analysis.windows import locate_star
from station.errors import AnalysisError

Plan = Generator[Step, StepRecord | None, Any]


def field_points(layout: str, n: int, width: int, height: int, margin: float, seed: int = 0):
    """Target pixels of a control-point layout over the field minus a margin.

    Parameters
    ----------
    layout : str
        ``grid`` (n x n), ``rings`` (n rings about the centre) or ``random`` (n * n uniform).
    n : int
        Points per side (grid, random) or rings.
    width, height : int
        Array size, px.
    margin : float
        Field margin, fraction of the half size.
    seed : int
        Seed of the random layout.

    Returns
    -------
    numpy.ndarray
        Target pixels (x, y) [k, 2], px.
    """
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
    """Pixels of the field-reference grids.

    Parameters
    ----------
    count : int
        4 or 8 points, on the axes first (x, y, -x, -y), then on the diagonals.
    radius : float
        Fraction of the half field.
    width, height : int
        Array size, px.

    Returns
    -------
    numpy.ndarray
        Pixels (x, y) [count, 2], px.
    """
    cx, cy = (width - 1) / 2, (height - 1) / 2
    hx, hy = radius * (width - 1) / 2, radius * (height - 1) / 2
    angles = np.radians([0, 90, 180, 270, 45, 135, 225, 315][:count])
    return np.column_stack([cx + hx * np.cos(angles), cy + hy * np.sin(angles)])


def tagged(plan: Plan, **meta: Any) -> Plan:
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


class Tracker:
    """Predicts where the star lands from the points measured so far (affine correction)."""

    def __init__(self) -> None:
        self.nominal: list[tuple[float, float]] = []
        self.measured: list[tuple[float, float]] = []

    def add(self, nominal, measured) -> None:
        self.nominal.append(tuple(nominal))
        self.measured.append(tuple(measured))

    def predict(self, nominal) -> tuple[float, float]:
        """Predicted star pixel (x, y) for a `nominal` one, px."""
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

    def track(self, nominal, record: StepRecord | None) -> None:
        """Feed the tracker with where the star really was (skipped in dry runs)."""
        if record is None:
            return
        try:
            col, row = locate_star(record.frames[0])
        except Exception:  # noqa: BLE001 - a missed point is reported by the analysis
            return
        self.add(nominal, (record.roi.col0 + col, record.roi.row0 + row))


def _tilt_pose(bench: Bench, x: float, y: float) -> dict[str, float]:
    """The stage pose that puts the star at pixel (x, y), no translation."""
    return {"X": 0.0, "Y": 0.0, "Z": 0.0, **bench.pose_for_pixel(x, y)}


def _reference_grids(proc: Any, bench: Bench, centre) -> Plan:
    """The centre reference grid (a locate frame and a dark only if `proc.reference.run` is given),
    then the field-reference grids; returns the star pixel found at the centre."""
    _, star = yield from reference_plan(
        bench,
        _tilt_pose(bench, *centre),
        proc.reference.steps_per_pixel,
        proc.reference.frames_per_position,
        proc.dark_frames,
        proc.reference.window_px,
        label_prefix="reference ",
        grid=not proc.reference.run,
    )
    camera = bench.camera
    field_refs = reference_field_pixels(
        proc.reference.field_points, proc.reference.field_radius, camera.width_px, camera.height_px
    )
    for k, (x, y) in enumerate(field_refs):
        yield from tagged(
            reference_plan(
                bench,
                _tilt_pose(bench, x, y),
                proc.reference.steps_per_pixel,
                proc.reference.frames_per_position,
                proc.dark_frames,
                proc.reference.window_px,
                label_prefix=f"reference {k + 1} ",
            ),
            field_reference=k + 1,
        )
    return star


def _point(proc: Any, bench: Bench, tracker: Tracker, label, pose, nominal, meta) -> Acquire:
    """One control point, read through a window about where the tracker expects the star."""
    x, y = tracker.predict(nominal)
    roi = readout_window(bench, x, y, proc.readout_px)
    return Acquire(label, pose=pose, frames=proc.frames_per_point, roi=roi, meta=meta)


def _field_grid(proc: Any, bench: Bench, tracker: Tracker) -> Plan:
    """The field control points of `proc.layout`, each tracked."""
    camera = bench.camera
    targets = field_points(
        proc.layout, proc.grid_n, camera.width_px, camera.height_px, proc.margin, proc.seed
    )
    for k, (x, y) in enumerate(targets):
        meta = {"role": "field", "point": k, "target_px": [x, y]}
        pose = _tilt_pose(bench, x, y)
        record = yield _point(proc, bench, tracker, f"field {k}", pose, (x, y), meta)
        tracker.track((x, y), record)


def _roll_circles(proc: Any, bench: Bench, tracker: Tracker, centre) -> Plan:
    """Roll steps about the boresight at the field radii `proc.roll_radii_px`."""
    radii = list(proc.roll_radii_px)
    rolls = np.linspace(-proc.roll_span_deg, proc.roll_span_deg, proc.roll_steps)
    for ring, radius in enumerate(radii if proc.roll_steps else []):
        tilt = bench.pose_for_pixel(centre[0] + radius, centre[1])
        for k, roll in enumerate(rolls):
            u, v, w = geometry.body_roll_pose(tilt["U"], tilt["V"], float(roll))
            pose = {"X": 0.0, "Y": 0.0, "Z": 0.0, "U": u, "V": v, "W": w}
            nominal = bench.predicted_pixel(pose)
            meta = {
                "role": "roll",
                "ring": ring,
                "roll_deg": float(roll),
                "target_px": list(nominal),
            }
            record = yield _point(proc, bench, tracker, f"roll {ring},{k}", pose, nominal, meta)
            tracker.track(nominal, record)


def distortion_plan(proc: Any, bench: Bench) -> Plan:
    """The steps of a distortion run (`procedures.distortion`, module docstring)."""
    centre = bench.nominal_principal_point_px()
    star = yield from _reference_grids(proc, bench, centre)
    tracker = Tracker()
    tracker.add(centre, star)
    yield from _field_grid(proc, bench, tracker)
    yield from _roll_circles(proc, bench, tracker, centre)
