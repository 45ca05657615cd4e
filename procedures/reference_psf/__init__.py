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

import json
from typing import Any

import numpy as np

from procedures.base import Param, Procedure
from procedures.centroiding import bench_optics
from procedures.progress import report_action
from procedures.steps import Acquire, StepRecord
from station.analysis.centroid import NoiseModel
from station.analysis.epsf import (
    GridOffsets,
    ReferenceEpsf,
    build_reference_epsf,
    epsf_spectrum,
    interleave,
)
from station.analysis.epsf_model import fit_pupil_model, register_with_pupil_model
from station.analysis.epsf_register import register_grid_offsets
from station.analysis.epsf_resample import fit_shift
from station.analysis.noise import estimate_noise_model
from station.analysis.windows import locate_star
from station.config import BenchConfig, load_config_text
from station.devices import Roi
from station.errors import AnalysisError
from station.files import dumps
from station.report import sections, summary

from .params import ReferenceGrid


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


CHI2_TOLERANCE = 0.25  # pupil model accepted while chi2/dof <= 1 + max(this, 4 sqrt(2/dof))


def stage_prior_px(config: BenchConfig | None) -> tuple[float | None, str]:
    """1-sigma stage positioning error as a spot displacement (px) and how it was obtained.

    Detector mount: ``[stage] accuracy_um * scale / pitch_um`` (the spot moves by
    ``move_mm * 1000 / pitch_um`` px per unit of the stage-axis scale). Sensor mount:
    ``[stage] repeatability_urad * 1e-6 * focal_length_mm * 1000 / pitch_um``."""
    if config is None:
        return None, "no bench configuration given: prior width estimated from the data"
    pitch_um = config.sensor.pixel_pitch_um
    stage = config.stage
    if config.bench.mount == "detector":
        if stage.accuracy_um is None:
            return None, "[stage] accuracy_um not stated: prior width estimated from the data"
        scale = stage.axes.scale or 1.0
        return stage.accuracy_um * scale / pitch_um, "[stage] accuracy_um"
    if stage.repeatability_urad is None:
        return None, "[stage] repeatability_urad not stated: prior width estimated from the data"
    focal_um = config.sensor.focal_length_mm * 1e3
    return stage.repeatability_urad * 1e-6 * focal_um / pitch_um, "[stage] repeatability_urad"


def grid_noise(
    dark, grid, read_noise_adu: float, gain_e_per_adu: float
) -> tuple[NoiseModel | None, str]:
    """Pixel noise of the grid frames (ADU) and its source: ``stated`` (both values > 0),
    ``estimated`` from the dark and grid frames (stated parts substituted), or None when the
    frames hold no noise to estimate (a noise-free simulation) and none is stated."""
    if read_noise_adu > 0 and gain_e_per_adu > 0:
        return NoiseModel(read_noise_adu, gain_e_per_adu), "stated"
    stacks = [np.asarray(dark.frames)] + [np.asarray(s.frames) for s in grid]
    if not any(len(f) > 1 and np.ptp(f, axis=0).max() > 0 for f in stacks):
        return None, "none: the frames hold no noise and read_noise_adu / gain_e_per_adu unset"
    est = estimate_noise_model(dark.frames, [s.frames for s in grid])
    model = NoiseModel(read_noise_adu or est.read_noise_adu, gain_e_per_adu or est.gain_e_per_adu)
    stated = [n for n, v in (("read noise", read_noise_adu), ("gain", gain_e_per_adu)) if v > 0]
    return model, "estimated" + (f" ({', '.join(stated)} stated)" if stated else "")


def grid_relative_flux(grid) -> tuple[np.ndarray, str]:
    """Relative source flux of each grid image (mean 1) and its source: the collimator's
    read-back intensity recorded with each step (its lamp monitor), or 1 for every image (a
    steady lamp) where a step records none. Not fitted from the images (see
    `epsf_model.register_with_pupil_model`)."""
    levels = [s.collimator.get("intensity") for s in grid]
    if all(isinstance(v, int | float) and v > 0 for v in levels):
        levels = np.asarray(levels, float)
        return levels / levels.mean(), "collimator read-back intensity"
    return np.ones(len(grid)), "steady lamp assumed (no collimator intensity recorded)"


def _mean_image_variance(images, noise: NoiseModel, n_frames: int, n_dark: int) -> np.ndarray:
    """Variance (ADU^2) of dark-subtracted mean images: signal shot noise and read noise of
    the `n_frames` lit frames plus the read noise of the `n_dark` dark frames."""
    shot = np.maximum(images, 0.0) / noise.gain_e_per_adu
    read = noise.read_noise_adu**2
    return (read + shot) / n_frames + read / n_dark


def _pupil_fit_quality(
    images, dx, dy, offsets: GridOffsets, optics, variance_fn, start=None
) -> dict:
    """chi2/dof of the pupil model fitted to the reference built at the pupil-model offsets
    (starting from `start`, the registration's last model), and the offsets' standard errors
    (px) from noise-weighted fits of each image against that model. ``variance_fn(adu) ->
    ADU^2`` is the noise of one mean grid image pixel. A sample's variance is that noise plus
    what the error of its image's registered offset makes of the image's slope
    (``(dg/dx sigma_x)^2 + (dg/dy sigma_y)^2``): the reference is built at estimated offsets."""
    ref = build_reference_epsf(images, dx, dy, actual=offsets)
    model = fit_pupil_model(ref, optics, start=start)
    m = ref.oversampling
    tab = model.tabulate(ref, oversampling=m, residual_correction=False)
    resid_adu = (ref.samples - tab.samples) * (images.sum() / m**2)
    h, w = images.shape[1:]
    fit = fit_shift(
        model.tabulate(ref, residual_correction=False).sampled(),
        images,
        np.full(len(images), -(w - 1) / 2.0),
        np.full(len(images), -(h - 1) / 2.0),
        np.asarray(offsets.dx_px),
        np.asarray(offsets.dy_px),
        variance_fn=variance_fn,
    )
    sigma_px = np.sqrt(np.maximum(fit.cov[:, [2, 3], [2, 3]], 0.0))
    slope_y, slope_x = np.gradient(np.asarray(images, float), axis=(1, 2))  # ADU / px
    registration_var = (slope_x * sigma_px[:, 0, None, None]) ** 2 + (
        slope_y * sigma_px[:, 1, None, None]
    ) ** 2
    prov = ref.provenance
    var_table = interleave(
        variance_fn(images) + registration_var, dx, dy, prov["star_x_px"], prov["star_y_px"]
    )[0]
    dof = resid_adu.size - (len(optics.noll) + 5)  # Zernike terms, fill, shift, flux, bg
    return {
        "chi2_per_dof": float(np.sum(resid_adu**2 / var_table) / dof),
        "dof": int(dof),
        "rms_residual_adu": float(np.sqrt(np.mean(resid_adu**2))),
        "noise_rms_adu": float(np.sqrt(np.mean(var_table))),
        "sigma_px": sigma_px,
        "model": model,
    }


def register_offsets(
    images,
    dx,
    dy,
    optics,
    config,
    dark,
    grid,
    read_noise_adu: float,
    gain_e_per_adu: float,
    registration: str = "auto",
) -> tuple[GridOffsets, dict]:
    """The grid offsets from the pupil model or model-free (module docstring), and the record
    of the choice: method, reason, fit quality against the noise, stage prior, and the
    estimated minus commanded offsets (px) with their 1-sigma uncertainties.

    `registration`: ``auto`` (the default of every procedure) uses the pupil model only when its
    fit reaches the noise, else the model-free one; ``pupil`` registers with the pupil model
    (the fit quality and the model-free estimate are recorded beside it, and a fit that misses
    the noise is flagged).
    """
    noise, noise_source = grid_noise(dark, grid, read_noise_adu, gain_e_per_adu)
    prior_px, prior_source = stage_prior_px(config)
    flux, flux_source = grid_relative_flux(grid)
    free = register_grid_offsets(images, dx, dy, prior_px, relative_flux=flux)
    pupil, pupil_model = register_with_pupil_model(images, dx, dy, optics, relative_flux=flux)
    record: dict[str, Any] = {
        "noise_source": noise_source,
        "relative_flux_source": flux_source,
        "stage_prior_px": free.prior_sigma_px,
        "stage_prior_stated": free.prior_stated,
        "stage_prior_source": prior_source,
        "model_free_truncation_rms_px": free.truncation_rms_px,
        "model_free_offset_error_px": np.column_stack(
            [free.offsets.dx_px - dx, free.offsets.dy_px - dy]
        ).tolist(),
        "pupil_model_offset_error_px": np.column_stack(
            [pupil.dx_px - dx, pupil.dy_px - dy]
        ).tolist(),
    }
    quality = None
    if noise is None:
        reason = "no noise model (none stated, none in the frames): model-free"
    else:
        n_frames, n_dark = grid[0].n_frames, dark.n_frames

        def variance_fn(adu):
            return _mean_image_variance(adu, noise, n_frames, n_dark)

        quality = _pupil_fit_quality(images, dx, dy, pupil, optics, variance_fn, pupil_model)
        limit = 1.0 + max(CHI2_TOLERANCE, 4.0 * np.sqrt(2.0 / quality["dof"]))
        chi2 = quality["chi2_per_dof"]
        record.update(
            pupil_model_chi2_per_dof=chi2,
            pupil_model_dof=quality["dof"],
            pupil_model_rms_residual_adu=quality["rms_residual_adu"],
            noise_rms_adu=quality["noise_rms_adu"],
            chi2_per_dof_limit=float(limit),
            pupil_model=quality["model"].start_parameters(),
        )
        if chi2 <= limit:
            reason = f"pupil model fit reaches the noise: chi2/dof {chi2:.3g} <= {limit:.3g}"
        else:
            reason = (
                f"pupil model fit does not reach the noise: chi2/dof {chi2:.3g} > {limit:.3g} "
                "(the optics lie outside the fitted model): model-free"
            )
    use_pupil = quality is not None and quality["chi2_per_dof"] <= record["chi2_per_dof_limit"]
    record["outside_model"] = not use_pupil
    if registration == "pupil" and not use_pupil:
        reason = reason.removesuffix(": model-free") + (
            "; registered with the pupil model all the same (registration = pupil; "
            "-p registration=auto switches to the model-free registration)"
        )
        use_pupil = True
    if use_pupil:
        chosen = pupil
        sigma = quality["sigma_px"] if quality is not None else np.full((len(dx), 2), np.nan)
    else:
        chosen, sigma = free.offsets, np.column_stack([free.sigma_x_px, free.sigma_y_px])
    record.update(
        method="pupil-model" if use_pupil else "model-free",
        reason=reason,
        offset_error_px=np.column_stack([chosen.dx_px - dx, chosen.dy_px - dy]).tolist(),
        offset_uncertainty_px=np.asarray(sigma).tolist(),
    )
    return chosen, record


def reference_from_steps(
    steps: list[StepRecord],
    window_px: int,
    optics,
    config: BenchConfig | None = None,
    read_noise_adu: float = 0.0,
    gain_e_per_adu: float = 0.0,
    registration: str = "auto",
) -> tuple[ReferenceEpsf, dict]:
    """Build the reference ePSF from stored dark + grid steps. Returns (reference, truth info).

    The offset registration (see the module docstring) is recorded in the reference's
    provenance (``offset_registration``); `config` gives the stage prior, `read_noise_adu` and
    `gain_e_per_adu` (> 0) state the noise."""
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
    report_action("registering the grid")
    offsets, record = register_offsets(
        images, dx, dy, optics, config, dark[-1], grid, read_noise_adu, gain_e_per_adu, registration
    )
    reference = build_reference_epsf(images, dx, dy, actual=offsets)
    reference.provenance.update(
        offset_registration=record,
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
            "estimated_offset_error_rms_px": _rms_px(est_dx - true_dx, est_dy - true_dy),
        }
        for method in ("model_free", "pupil_model"):
            err = np.array(record[f"{method}_offset_error_px"])
            truth[f"{method}_offset_error_rms_px"] = _rms_px(
                err[:, 0] + dx - true_dx, err[:, 1] + dy - true_dy
            )
    return reference, truth


def _rms_px(ex: np.ndarray, ey: np.ndarray) -> float:
    """RMS over images and both axes (px)."""
    return float(np.sqrt(np.mean(ex**2 + ey**2) / 2))


class ReferencePsf(Procedure):
    """Reference ePSF from an M x M sub-pixel grid (Cao et al. 2019, eq. 4)."""

    name = "reference-psf"
    title = "Reference ePSF (M x M sub-pixel grid)"
    roles = {"locate": (), "dark": (), "grid": ("spot_offset_px", "star_px")}
    report_arrays = ("reference_epsf",)
    report_section = staticmethod(sections.reference_psf)
    summary_figures = staticmethod(summary.reference_figures)

    # the reference grid's parameters (`params.ReferenceGrid`), under their own names: this
    # procedure is the grid
    steps_per_pixel = ReferenceGrid.steps_per_pixel
    frames_per_position = ReferenceGrid.frames_per_position
    dark_frames = Param(
        20, minimum=1, maximum=10000, unit="frames", help="frames of the dark (shutter closed)"
    )
    window_px = ReferenceGrid.window_px
    registration = ReferenceGrid.registration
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
        help="fixed conversion gain; 0: from the grid frames",
    )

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
        reference, truth = reference_from_steps(
            steps,
            self.window_px,
            bench_optics(config),
            config,
            self.read_noise_adu,
            self.gain_e_per_adu,
            self.registration,
        )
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
            "offset_registration": prov["offset_registration"],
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
