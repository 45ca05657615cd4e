"""Reference-PSF procedure: the M x M sub-pixel image grid and the reference ePSF.

Cao et al. 2019, eq. 4: the spot is moved over the detector in an M x M grid of steps
1/M px (offsets -0.5, -0.5 + 1/M, ..., covering one pixel), N frames are averaged at each
position, a dark (shutter closed) is subtracted, and the M x M images are interleaved
into one reference sampled every 1/M px. Past the paper, the actual offset and flux of
each image are estimated from the data (stage errors and lamp drift are real), and the
reference's spectrum tells whether M was enough.

Sign convention: grid node (i, j) commands a spot displacement on the detector of
``(dx, dy) = (-0.5 + i/M, -0.5 + j/M)`` px; the bench turns it into a stage move (detector
mount: a translation through `stage.axes`; sensor mount: a small rotation).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from procedures.base import Param, Procedure
from procedures.centroiding import bench_optics
from procedures.steps import Acquire, StepRecord
from station.analysis.epsf import ReferenceEpsf, build_reference_epsf, epsf_spectrum
from station.analysis.epsf_model import estimate_grid_offsets
from station.analysis.windows import locate_star
from station.config import load_config_text
from station.devices import Roi
from station.errors import AnalysisError
from station.files import dumps
from station.report import sections


def subpixel_grid(steps_per_pixel: int) -> list[tuple[int, int, float, float]]:
    """Grid nodes (i, j, dx_px, dy_px), x fastest, offsets -0.5 + k / M."""
    m = steps_per_pixel
    return [(i, j, -0.5 + i / m, -0.5 + j / m) for j in range(m) for i in range(m)]


def readout_window(bench, col: float, row: float, size_px: int) -> Roi:
    """A `size_px` square readout window centred on sensor pixel (col, row), inside the sensor."""
    camera = bench.camera
    half = size_px // 2
    col0 = int(min(max(round(col) - half, 0), camera.width_px - size_px))
    row0 = int(min(max(round(row) - half, 0), camera.height_px - size_px))
    return Roi(col0, row0, size_px, size_px)


def home_pose(bench, x_px: float | None, y_px: float | None) -> dict[str, float]:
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


def grid_pose(bench, base: dict[str, float], star_px: tuple[float, float], dx: float, dy: float):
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
    bench,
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


def reference_from_steps(
    steps: list[StepRecord], window_px: int, optics
) -> tuple[ReferenceEpsf, dict]:
    """Build the reference ePSF from stored dark + grid steps. Returns (reference, truth info)."""
    dark = [s for s in steps if s.meta.get("role") == "dark"]
    grid = [s for s in steps if s.meta.get("role") == "grid"]
    if not dark or not grid:
        raise AnalysisError("the run holds no dark and grid steps: run the reference-psf procedure")
    dark_mean = dark[-1].mean_frame()
    star_col, star_row = grid[0].meta["star_px"]
    roi = grid[0].roi
    c_lo = int(round(star_col)) - roi.col0 - window_px // 2
    r_lo = int(round(star_row)) - roi.row0 - window_px // 2
    if c_lo < 0 or r_lo < 0 or c_lo + window_px > roi.width or r_lo + window_px > roi.height:
        raise AnalysisError(f"a {window_px} px reference window does not fit the readout window")
    images = np.stack(
        [
            (s.mean_frame() - dark_mean)[r_lo : r_lo + window_px, c_lo : c_lo + window_px]
            for s in grid
        ]
    )
    dx = np.array([s.meta["spot_offset_px"][0] for s in grid])
    dy = np.array([s.meta["spot_offset_px"][1] for s in grid])
    offsets = estimate_grid_offsets(images, dx, dy, optics)
    reference = build_reference_epsf(images, dx, dy, actual=offsets)
    reference.provenance.update(
        window_origin_px=[roi.col0 + c_lo, roi.row0 + r_lo],
        steps=[s.index for s in grid],
        dark_step=dark[-1].index,
    )
    truth: dict[str, Any] = {}
    if "truth_x_px" in grid[0].camera_meta:
        tx = np.array([np.mean(s.camera_meta["truth_x_px"]) for s in grid])
        ty = np.array([np.mean(s.camera_meta["truth_y_px"]) for s in grid])
        true_dx = tx - tx.mean() + dx.mean()
        true_dy = ty - ty.mean() + dy.mean()
        est_dx = np.array(reference.provenance["dx_estimated_px"])
        est_dy = np.array(reference.provenance["dy_estimated_px"])
        truth = {
            "true_offsets_px": np.column_stack([true_dx, true_dy]).tolist(),
            "commanded_offset_error_rms_px": float(
                np.sqrt(np.mean((dx - true_dx) ** 2 + (dy - true_dy) ** 2) / 2)
            ),
            "estimated_offset_error_rms_px": float(
                np.sqrt(np.mean((est_dx - true_dx) ** 2 + (est_dy - true_dy) ** 2) / 2)
            ),
        }
    return reference, truth


class ReferencePsf(Procedure):
    """Reference ePSF from an M x M sub-pixel grid (Cao et al. 2019, eq. 4)."""

    name = "reference-psf"
    title = "Reference ePSF (M x M sub-pixel grid)"
    roles = {"locate": (), "dark": (), "grid": ("spot_offset_px", "star_px")}
    report_arrays = ("reference_epsf",)
    report_section = staticmethod(sections.reference_psf)

    steps_per_pixel = Param(4, minimum=2, maximum=16, help="M: grid steps per pixel")
    frames_per_position = Param(
        20, minimum=1, maximum=10000, unit="frames", help="frames averaged at each grid position"
    )
    dark_frames = Param(
        20, minimum=1, maximum=10000, unit="frames", help="frames of the dark (shutter closed)"
    )
    window_px = Param(7, minimum=3, maximum=31, unit="px", help="reference window size")

    def plan(self, bench):
        yield from reference_plan(
            bench,
            home_pose(bench, None, None),
            self.steps_per_pixel,
            self.frames_per_position,
            self.dark_frames,
            self.window_px,
        )

    def analyze(self, run) -> dict[str, Any]:
        steps = list(run.steps())
        config = load_config_text(run.config_text(), f"{run.path}/config.toml")
        reference, truth = reference_from_steps(steps, self.window_px, bench_optics(config))
        spectrum = epsf_spectrum(reference)
        run.save_array("reference_epsf", **_arrays(reference), spectrum=spectrum.radial_power)
        prov = reference.provenance
        section = {
            "oversampling": reference.oversampling,
            "window_px": self.window_px,
            "centroid_px": [reference.centroid_x_px, reference.centroid_y_px],
            "window_origin_px": prov["window_origin_px"],
            "energy_above_nyquist": spectrum.fraction_above_nyquist,
            "m_sufficient": spectrum.enough,
            "recommended_m": spectrum.recommended_m,
            "spectrum_slope": spectrum.slope,
            "estimated_offsets_px": np.column_stack(
                [prov["dx_estimated_px"], prov["dy_estimated_px"]]
            ).tolist(),
            "commanded_offsets_px": np.column_stack(
                [prov["dx_commanded_px"], prov["dy_commanded_px"]]
            ).tolist(),
            "flux_relative": prov["relative_flux"],
            "flux_adu": reference.flux_adu,
        }
        if truth:
            section["truth"] = truth
        return section


def _arrays(reference: ReferenceEpsf) -> dict[str, np.ndarray]:
    """The reference as arrays for `results/reference_epsf.npz` (see ReferenceEpsf.to_dict);
    the provenance is kept as a JSON string."""
    out = {}
    for key, value in reference.to_dict().items():
        if key == "provenance":
            out["provenance_json"] = np.asarray(dumps(value))
        elif value is not None:
            out[key] = np.asarray(value)
    return out


def load_reference(run) -> ReferenceEpsf:
    """The reference ePSF stored by a reference-psf (or scurve) run."""
    arrays = run.load_array("reference_epsf")
    data = {
        key: (value.item() if value.ndim == 0 else value)
        for key, value in arrays.items()
        if key not in ("spectrum", "provenance_json")
    }
    data["provenance"] = {**json.loads(str(arrays["provenance_json"])), "run_id": run.run_id}
    return ReferenceEpsf.from_dict(data)
