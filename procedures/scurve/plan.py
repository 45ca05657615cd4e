"""The S-curve plan: the reference grid (shared sub-plan), then the scan (a grid of spot
offsets, or the phase scan's shuffled visits of sub-pixel phase nodes)."""

from __future__ import annotations

import numpy as np

from procedures.bench_protocol import Bench
from procedures.reference_psf import grid_pose, home_pose, reference_plan
from procedures.steps import Acquire

PHASE_ORDER_SEED = 1  # the phase scan's fixed shuffle of its visits


def scan_offsets(
    step_px: float, span_x_px: float, span_y_px: float
) -> list[tuple[int, int, float, float]]:
    """Scan nodes (i, j, dx_px, dy_px), x fastest, centred on the start position."""
    nx = int(round(span_x_px / step_px)) + 1
    ny = int(round(span_y_px / step_px)) + 1
    return [
        (i, j, -span_x_px / 2 + i * step_px, -span_y_px / 2 + j * step_px)
        for j in range(ny)
        for i in range(nx)
    ]


def phase_visits(
    step_px: float, phase_pixels: int
) -> list[tuple[int, int, int, int, float, float]]:
    """Phase-scan visits (i, j, kx, ky, dx_px, dy_px) in acquisition order.

    Node (i, j) is the sub-pixel phase (-0.5 + (i + 1/2) / n, -0.5 + (j + 1/2) / n) px,
    n = round(1 / step_px), i, j < n: no node sits on a half-pixel position, where the
    window's centre pixel would depend on the stage error. It is visited at (kx + phase_x,
    ky + phase_y) for every pixel offset kx, ky in range(phase_pixels) - phase_pixels // 2,
    relative to the start position. The order is a fixed pseudo-random permutation, so
    neighbouring visits are on different pixels and phases and neither drift nor a stage
    error that depends on the position lines up with the phase.
    """
    n = max(int(round(1.0 / step_px)), 2)
    half = phase_pixels // 2
    visits = [
        (
            i,
            j,
            kx - half,
            ky - half,
            kx - half + (i + 0.5) / n - 0.5,
            ky - half + (j + 0.5) / n - 0.5,
        )
        for j in range(n)
        for i in range(n)
        for ky in range(phase_pixels)
        for kx in range(phase_pixels)
    ]
    order = np.random.default_rng(PHASE_ORDER_SEED).permutation(len(visits))
    return [visits[k] for k in order]


def scurve_plan(proc, bench: Bench):
    """The S-curve plan of `proc`: the reference grid (or, with an external reference, only
    the locate and dark steps), then the scan steps (role ``scan``)."""
    base = home_pose(bench, None, None)
    # With an external reference the run only locates the star and takes a dark.
    roi, star = yield from reference_plan(
        bench,
        base,
        proc.reference.steps_per_pixel,
        proc.reference.frames_per_position,
        proc.dark_frames,
        proc.reference.window_px,
        label_prefix="" if proc.reference.run else "reference ",
        grid=not proc.reference.run,
    )
    if proc.scan == "phase":
        nodes = [
            (i, j, [kx, ky], dx, dy)
            for i, j, kx, ky, dx, dy in phase_visits(proc.step_px, proc.phase_pixels)
        ]
    else:
        nodes = [
            (i, j, None, dx, dy)
            for i, j, dx, dy in scan_offsets(proc.step_px, proc.span_x_px, proc.span_y_px)
        ]
    for i, j, visit, dx, dy in nodes:
        meta = {"role": "scan", "scan": [i, j], "spot_offset_px": [dx, dy]}
        if visit is not None:
            meta["visit"] = visit
        yield Acquire(
            f"scan {i},{j}" + ("" if visit is None else f" on {visit[0]},{visit[1]}"),
            pose=grid_pose(bench, base, star, dx, dy),
            frames=proc.frames_per_position,
            roi=roi,
            meta=meta,
        )
