"""S-curve procedure: systematic centroid error against sub-pixel position, per algorithm.

The spot is scanned over a grid (default 0.1 px steps, 2 px along x and 1 px along y:
21 x 11 = 231 positions, 20 frames each). Each frame's centroid window is centred on its
brightest pixel, as a star sensor does. Every algorithm's error is computed against the
commanded displacement, fitting the unknown constant offset (and the stage-to-detector
rotation and scale where the config leaves them open) jointly with pixel-period harmonics
(`station.analysis.scurve`). On a simulated bench the same figures are also scored against
the simulator's true spot positions (key ``truth``).

The reference ePSF comes from `--reference RUN` (a reference-psf run) or, by default, is
built in this run first from its own M x M grid.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from procedures.base import Param, Procedure
from procedures.budgets import scurve_uncertainty, temperatures_c
from procedures.centroiding import bench_centroider, bench_optics
from procedures.reference_psf import (
    ReferencePsf,
    grid_pose,
    home_pose,
    load_reference,
    reference_from_steps,
    reference_plan,
)
from procedures.steps import Acquire
from station.analysis.centroid import NoiseModel, fit_sine_compensation
from station.analysis.centroiders import ALGORITHMS
from station.analysis.noise import estimate_noise_model
from station.analysis.scurve import error_stats, fit_scurve
from station.analysis.windows import cut_windows
from station.config import load_config_text
from station.errors import AnalysisError
from station.report import sections
from station.report.signoff import SCURVE_RMS_LIMIT
from station.runfile import Run

ALL_ALGORITHMS = ",".join(ALGORITHMS)
DEFAULT_ALGORITHM = "epsf_model"
PAPER_RMS_PX = {"cog": 0.040, "resampling": 0.006}  # Cao et al. 2019, simulation, defocus 0.6


class Scurve(Procedure):
    """Centroid S-curves for several algorithms (Cao et al. 2019, section 4)."""

    name = "scurve"
    title = "Centroid S-curves"
    roles = {**ReferencePsf.roles, "scan": ("spot_offset_px",)}
    report_arrays = ("scurve",)
    report_section = staticmethod(sections.scurve)
    acceptance_limits = {"scurve_rms_max_px": SCURVE_RMS_LIMIT}

    step_px = Param(0.1, minimum=0.005, maximum=0.5, unit="px", help="scan step on the detector")
    span_x_px = Param(2.0, minimum=0.0, maximum=10.0, unit="px", help="scan length along x")
    span_y_px = Param(1.0, minimum=0.0, maximum=10.0, unit="px", help="scan length along y")
    frames_per_position = Param(
        20, minimum=2, maximum=10000, unit="frames", help="frames at each scan position"
    )
    window_px = Param(5, minimum=3, maximum=15, unit="px", help="centroid window size")
    algorithms = Param(ALL_ALGORITHMS, help="comma-separated centroid algorithms")
    reference = Param("", help="reference-psf run directory; empty: build it in this run")
    steps_per_pixel = Param(4, minimum=2, maximum=16, help="M of the reference grid")
    reference_frames = Param(
        20, minimum=1, maximum=10000, unit="frames", help="frames per reference grid position"
    )
    dark_frames = Param(20, minimum=1, maximum=10000, unit="frames", help="dark frames")
    reference_window_px = Param(
        7, minimum=3, maximum=31, unit="px", help="reference ePSF window size"
    )
    read_noise_adu = Param(
        0.0, minimum=0.0, unit="ADU", help="fixed read noise (e.g. EMVA 1288); 0: from the dark"
    )
    gain_e_per_adu = Param(
        0.0, minimum=0.0, unit="e-/ADU", help="fixed conversion gain; 0: from the scan frames"
    )

    def scan_offsets(self) -> list[tuple[int, int, float, float]]:
        """Scan nodes (i, j, dx_px, dy_px), x fastest, centred on the start position."""
        nx = int(round(self.span_x_px / self.step_px)) + 1
        ny = int(round(self.span_y_px / self.step_px)) + 1
        return [
            (i, j, -self.span_x_px / 2 + i * self.step_px, -self.span_y_px / 2 + j * self.step_px)
            for j in range(ny)
            for i in range(nx)
        ]

    def plan(self, bench):
        base = home_pose(bench, None, None)
        # With an external reference the run only locates the star and takes a dark.
        roi, star = yield from reference_plan(
            bench,
            base,
            self.steps_per_pixel,
            self.reference_frames,
            self.dark_frames,
            self.reference_window_px,
            label_prefix="" if self.reference else "reference ",
            grid=not self.reference,
        )
        for i, j, dx, dy in self.scan_offsets():
            yield Acquire(
                f"scan {i},{j}",
                pose=grid_pose(bench, base, star, dx, dy),
                frames=self.frames_per_position,
                roi=roi,
                meta={"role": "scan", "scan": [i, j], "spot_offset_px": [dx, dy]},
            )

    def analyze(self, run: Run) -> dict[str, Any]:
        config = load_config_text(run.config_text(), f"{run.path}/config.toml")
        steps = list(run.steps())
        scan = [s for s in steps if s.meta.get("role") == "scan"]
        if not scan:
            raise AnalysisError("the run holds no scan steps")
        if self.reference:
            reference_run = Run.open(self.reference)
            reference = load_reference(reference_run)
            grid_steps = list(reference_run.steps())
        else:
            reference, _ = reference_from_steps(
                steps,
                self.reference_window_px,
                bench_optics(config),
                config,
                self.read_noise_adu,
                self.gain_e_per_adu,
            )
            grid_steps = steps
        dark = [s for s in steps if s.meta.get("role") == "dark"]
        noise = self._noise_model(dark, scan)
        saturation = 2**config.sensor.bit_depth - 1
        names = [a.strip() for a in self.algorithms.split(",") if a.strip()]
        commanded = np.array([s.meta["spot_offset_px"] for s in scan])
        axes = config.stage.axes
        fixed = np.eye(2) if axes.rotation_deg is not None and axes.scale is not None else None
        truth_px = _truth_positions(scan)

        windows, col0, row0 = _scan_windows(scan, self.window_px)
        n_pos, n_frames = len(scan), scan[0].n_frames
        section: dict[str, Any] = {
            "default_algorithm": DEFAULT_ALGORITHM if DEFAULT_ALGORITHM in names else names[0],
            "algorithms": {},
            "paper": PAPER_RMS_PX,
            "positions": n_pos,
            "frames_per_position": n_frames,
            "noise_model": {
                "read_noise_adu": noise.read_noise_adu,
                "gain_e_per_adu": noise.gain_e_per_adu,
                "bias_adu": noise.bias_adu,
            },
        }
        arrays: dict[str, np.ndarray] = {"true_offset_px": commanded}
        if truth_px is not None:
            section["truth"] = {}
            arrays["truth_px"] = truth_px
        for name in names:
            centroider = _centroider(name, config, reference, noise, grid_steps, self)
            result = centroider(windows, col0, row0, saturation_adu=saturation)
            xy = np.column_stack([result.x_px, result.y_px]).reshape(n_pos, n_frames, 2)
            mean = xy.mean(axis=1)
            fit = fit_scurve(commanded, mean, xy, fixed_matrix=fixed)
            stats = fit.stats.to_dict()
            stats.update(
                rotation_deg=fit.rotation_deg, scale=fit.scale, bad_windows=int((~result.ok).sum())
            )
            section["algorithms"][name] = stats
            arrays[f"err_{name}"] = fit.errors_px
            if truth_px is not None:
                errors = mean - truth_px
                section["truth"][name] = error_stats(errors, xy).to_dict()
                arrays[f"truth_err_{name}"] = errors
        section["uncertainty"] = scurve_uncertainty(
            section["algorithms"], n_pos, n_frames, config, run.header, temperatures_c(scan)
        )
        if "offset_registration" in reference.provenance:
            section["reference_registration"] = reference.provenance["offset_registration"]
        run.save_array("scurve", **arrays)
        return section

    def _noise_model(self, dark, scan) -> NoiseModel:
        """Pixel noise (ADU) estimated from the dark and the scan frames, with the read noise
        and the gain replaced by the fixed values where given (> 0). A noise-free simulated
        bench has no noise to estimate: fix both to compare it with a noisy run."""
        noise = estimate_noise_model(dark[-1].frames if dark else None, [s.frames for s in scan])
        return NoiseModel(
            read_noise_adu=self.read_noise_adu or noise.read_noise_adu,
            gain_e_per_adu=self.gain_e_per_adu or noise.gain_e_per_adu,
            bias_adu=noise.bias_adu,
        )

    def live_summary(self, record) -> str:
        mean = record.mean_frame()
        return f"{record.label}: peak {mean.max():.0f} ADU"


def _scan_windows(scan, window_px: int):
    """Windows of every frame of every scan step, each centred on its brightest pixel."""
    parts = [cut_windows(s.frames, s.roi.col0, s.roi.row0, window_px) for s in scan]
    windows = np.concatenate([p[0] for p in parts])
    col0 = np.concatenate([p[1] for p in parts])
    row0 = np.concatenate([p[2] for p in parts])
    return windows, col0, row0


def _truth_positions(scan) -> np.ndarray | None:
    """Mean true spot position per scan step (simulated bench only)."""
    if "truth_x_px" not in scan[0].camera_meta:
        return None
    return np.array(
        [[np.mean(s.camera_meta["truth_x_px"]), np.mean(s.camera_meta["truth_y_px"])] for s in scan]
    )


def _centroider(name: str, config, reference, noise: NoiseModel, grid_steps, proc):
    """Build one algorithm; cog_sine is calibrated on the reference grid, never on the scan."""
    if name != "cog_sine":
        return bench_centroider(name, config, reference, noise)
    grid = [s for s in grid_steps if s.meta.get("role") == "grid"]
    if not grid:
        raise AnalysisError("cog_sine needs the reference grid steps to fit its sine model")
    base = bench_centroider("cog_threshold", config, noise=noise)
    measured, true = [], []
    prov = reference.provenance
    star_x = prov["window_origin_px"][0] + prov["star_x_px"] + reference.centroid_x_px
    star_y = prov["window_origin_px"][1] + prov["star_y_px"] + reference.centroid_y_px
    dx_est = prov.get("dx_estimated_px", prov["dx_commanded_px"])
    dy_est = prov.get("dy_estimated_px", prov["dy_commanded_px"])
    for k, step in enumerate(grid):
        windows, c0, r0 = cut_windows(step.frames, step.roi.col0, step.roi.row0, proc.window_px)
        result = base(windows, c0, r0)
        measured.append([result.x_px.mean(), result.y_px.mean()])
        true.append([star_x + dx_est[k], star_y + dy_est[k]])
    measured, true = np.array(measured), np.array(true)
    return bench_centroider(
        "cog_sine",
        config,
        noise=noise,
        compensation_x=fit_sine_compensation(true[:, 0], measured[:, 0]),
        compensation_y=fit_sine_compensation(true[:, 1], measured[:, 1]),
    )
