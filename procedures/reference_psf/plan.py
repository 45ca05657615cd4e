"""The reference grid's plan: locate the star, take a dark, step the spot over an M x M
sub-pixel grid (shared by every procedure that builds a reference ePSF).

Sign convention: grid node (i, j) commands a spot displacement on the detector of
``(dx, dy) = (-0.5 + i/M, -0.5 + j/M)`` px; the bench turns it into a stage move (detector
mount: a translation through `stage.axes`; sensor mount: a small rotation).
"""

from __future__ import annotations

from procedures.bench_protocol import Bench
from procedures.steps import Acquire
from station.analysis.windows import locate_star
from station.devices import Roi


def subpixel_grid(steps_per_pixel: int) -> list[tuple[int, int, float, float]]:
    """Grid nodes (i, j, dx_px, dy_px), x fastest, offsets -0.5 + k / M."""
    m = steps_per_pixel
    return [(i, j, -0.5 + i / m, -0.5 + j / m) for j in range(m) for i in range(m)]


def readout_window(bench: Bench, col: float, row: float, size_px: int) -> Roi:
    """A `size_px` square readout window centred on sensor pixel (col, row), inside the sensor."""
    camera = bench.camera
    half = size_px // 2
    col0 = int(min(max(round(col) - half, 0), camera.width_px - size_px))
    row0 = int(min(max(round(row) - half, 0), camera.height_px - size_px))
    return Roi(col0, row0, size_px, size_px)


def home_pose(bench: Bench, x_px: float | None, y_px: float | None) -> dict[str, float]:
    """Stage pose where the grid is built: detector mount at the origin; sensor mount aimed at
    pixel (x, y) (default the array centre)."""
    if bench.mount == "detector":
        return {"X": 0.0, "Y": 0.0, "Z": 0.0}
    cx, cy = bench.nominal_principal_point_px()
    return {
        "X": 0.0,
        "Y": 0.0,
        "Z": 0.0,
        **bench.pose_for_pixel(cx if x_px is None else x_px, cy if y_px is None else y_px),
    }


def grid_pose(
    bench: Bench, base: dict[str, float], star_px: tuple[float, float], dx: float, dy: float
):
    """Stage pose that moves the spot by (dx, dy) px from `star_px` (where `base` puts it)."""
    if bench.mount == "detector":
        return bench.spot_offset_pose(dx, dy, base)
    pose = dict(base)
    # Small rotations: the nominal model's local derivative of angle per pixel.
    aimed = bench.pose_for_pixel(star_px[0] + dx, star_px[1] + dy, base.get("W", 0.0))
    nominal = bench.pose_for_pixel(star_px[0], star_px[1], base.get("W", 0.0))
    for axis in ("U", "V"):
        pose[axis] = base[axis] + aimed[axis] - nominal[axis]
    return pose


def reference_plan(
    bench: Bench,
    base: dict[str, float],
    steps_per_pixel: int,
    frames_per_position: int,
    dark_frames: int,
    window_px: int,
    label_prefix: str = "",
    grid: bool = True,
):
    """Locate, dark and grid steps (shared with the S-curve procedure); returns (roi, star).

    `star` is the sensor pixel (col, row) where `base` puts the spot, found with one full frame.
    """
    size = max(bench.config.camera.window_px, window_px + 4)
    located = yield Acquire(
        f"{label_prefix}locate", pose=base, frames=1, roi=None, meta={"role": "locate"}
    )
    if located is None:  # dry run: assume the nominal spot position
        star = (
            bench.predicted_pixel(base)
            if bench.mount == "sensor"
            else ((bench.camera.width_px - 1) / 2, (bench.camera.height_px - 1) / 2)
        )
    else:
        col, row = locate_star(located.mean_frame())
        star = (located.roi.col0 + col, located.roi.row0 + row)
    roi = readout_window(bench, star[0], star[1], size)
    yield Acquire(
        f"{label_prefix}dark",
        pose=None,
        frames=dark_frames,
        shutter_open=False,
        roi=roi,
        meta={"role": "dark"},
    )
    for i, j, dx, dy in subpixel_grid(steps_per_pixel) if grid else ():
        yield Acquire(
            f"{label_prefix}grid {i},{j}",
            pose=grid_pose(bench, base, star, dx, dy),
            frames=frames_per_position,
            roi=roi,
            meta={
                "role": "grid",
                "grid": [i, j],
                "spot_offset_px": [dx, dy],
                "star_px": [float(star[0]), float(star[1])],
            },
        )
    return roi, star
