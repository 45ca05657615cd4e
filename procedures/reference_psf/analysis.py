"""The reference ePSF from stored dark + grid steps: offset registration, interleaving, the
reference's spectrum (see the package docstring)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from procedures.centroiding import bench_optics
from procedures.noise_rule import NoiseStatement, resolve_noise
from procedures.progress import report_action
from procedures.steps import StepRecord
from station.analysis.centroid import NoiseModel
from station.analysis.epsf import (
    GridOffsets,
    ReferenceEpsf,
    build_reference_epsf,
    epsf_spectrum,
    interleave,
)
from station.analysis.epsf_model import (
    PupilOptics,
    fit_pupil_model,
    register_with_pupil_model,
)
from station.analysis.epsf_register import register_grid_offsets
from station.analysis.epsf_resample import fit_shift
from station.config import BenchConfig, load_config_text
from station.errors import AnalysisError
from station.files import dumps

from .results import ReferencePsfResults, ReferenceTruth

CHI2_TOLERANCE = 0.25  # pupil model accepted while chi2/dof <= 1 + max(this, 4 sqrt(2/dof))


def stage_prior_px(config: BenchConfig | None) -> tuple[float | None, str]:
    """1-sigma stage positioning error as a spot displacement (px) and how it was obtained.

    Detector mount: ``[stage] accuracy_um * scale / pitch_um`` (the spot moves by
    ``move_mm * 1000 / pitch_um`` px per unit of the stage-axis scale). Sensor mount:
    ``[stage] repeatability_urad * 1e-6 * focal_length_mm * 1000 / pitch_um``.

    Parameters
    ----------
    config : BenchConfig or None
        The bench config; None: no prior stated.

    Returns
    -------
    prior_px : float or None
        The 1-sigma prior (px); None: the registration estimates its width from the data.
    source : str
        Which config key it came from, or why there is none.
    """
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
    """Pixel noise of the dark-subtracted grid frames (ADU, bias 0) and its source label, by
    the one noise rule (`procedures.noise_rule`): None and ``none`` when the frames hold no
    noise to estimate (a noise-free simulation) and it is not stated in full."""
    resolved = resolve_noise(
        NoiseStatement(read_noise_adu, gain_e_per_adu),
        dark.frames,
        [s.frames for s in grid],
        "grid frames",
        bias_adu=0.0,
    )
    return resolved.model, resolved.source


def grid_relative_flux(grid) -> tuple[np.ndarray, str]:
    """Relative source flux of each grid image (mean 1) and its source: the collimator's
    read-back intensity recorded with each step (its lamp monitor), or 1 for every image (a
    steady lamp) where a step records none. Not fitted from the images (see
    `epsf_model.register_with_pupil_model`).

    Parameters
    ----------
    grid : list of StepRecord
        The grid steps, with the collimator state recorded at each.

    Returns
    -------
    flux : ndarray, shape (len(grid),)
        Relative flux of each image, mean 1.
    source : str
        Where it came from.
    """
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


@dataclass(frozen=True)
class GridInputs:
    """What the reference grid's analysis needs from the config and the procedure, read once
    (`grid_inputs`) and handed down: the reference window (px), the optics the config states
    (`procedures.centroiding.bench_optics`), the stage prior (1 sigma, px; None: estimated from
    the data) and its source, the stated noise, and the registration rule (``auto`` or
    ``pupil``)."""

    window_px: int
    optics: PupilOptics
    stage_prior_px: float | None = None
    stage_prior_source: str = "no bench configuration given: prior width estimated from the data"
    noise: NoiseStatement = NoiseStatement()
    registration: str = "auto"


def grid_inputs(
    config: BenchConfig | None,
    window_px: int,
    optics: PupilOptics,
    noise: NoiseStatement | None = None,
    registration: str = "auto",
) -> GridInputs:
    """`GridInputs` of a bench `config` (None: no stage prior stated)."""
    prior_px, prior_source = stage_prior_px(config)
    statement = noise or NoiseStatement()
    return GridInputs(window_px, optics, prior_px, prior_source, statement, registration)


@dataclass
class _Registrations:
    """Both registrations of the grid: model-free and with the pupil model (px offsets), with
    the pupil model's fit, and the record of both (``offset_registration``)."""

    free: Any
    pupil: GridOffsets
    pupil_model: Any
    record: dict[str, Any]


def _both_registrations(images, dx, dy, grid, inputs: GridInputs, noise_source: str):
    """The model-free and the pupil-model offsets of the grid images, and their record."""
    flux, flux_source = grid_relative_flux(grid)
    free = register_grid_offsets(images, dx, dy, inputs.stage_prior_px, relative_flux=flux)
    pupil, pupil_model = register_with_pupil_model(
        images, dx, dy, inputs.optics, relative_flux=flux
    )
    record: dict[str, Any] = {
        "noise_source": noise_source,
        "relative_flux_source": flux_source,
        "stage_prior_px": free.prior_sigma_px,
        "stage_prior_stated": free.prior_stated,
        "stage_prior_source": inputs.stage_prior_source,
        "model_free_truncation_rms_px": free.truncation_rms_px,
        "model_free_offset_error_px": np.column_stack(
            [free.offsets.dx_px - dx, free.offsets.dy_px - dy]
        ).tolist(),
        "pupil_model_offset_error_px": np.column_stack(
            [pupil.dx_px - dx, pupil.dy_px - dy]
        ).tolist(),
    }
    return _Registrations(free, pupil, pupil_model, record)


def _judge_pupil_fit(images, dx, dy, regs: _Registrations, noise, n_frames, n_dark, optics):
    """The pupil model's fit against the noise of the grid images (recorded in `regs.record`)
    and the reason of the ``auto`` rule's choice; (quality, reason), quality None without a
    noise model."""
    if noise is None:
        return None, "no noise model (none stated, none in the frames): model-free"

    def variance_fn(adu):
        return _mean_image_variance(adu, noise, n_frames, n_dark)

    quality = _pupil_fit_quality(images, dx, dy, regs.pupil, optics, variance_fn, regs.pupil_model)
    limit = 1.0 + max(CHI2_TOLERANCE, 4.0 * np.sqrt(2.0 / quality["dof"]))
    chi2 = quality["chi2_per_dof"]
    regs.record.update(
        pupil_model_chi2_per_dof=chi2,
        pupil_model_dof=quality["dof"],
        pupil_model_rms_residual_adu=quality["rms_residual_adu"],
        noise_rms_adu=quality["noise_rms_adu"],
        chi2_per_dof_limit=float(limit),
        pupil_model=quality["model"].start_parameters(),
    )
    if chi2 <= limit:
        return quality, f"pupil model fit reaches the noise: chi2/dof {chi2:.3g} <= {limit:.3g}"
    return quality, (
        f"pupil model fit does not reach the noise: chi2/dof {chi2:.3g} > {limit:.3g} "
        "(the optics lie outside the fitted model): model-free"
    )


def register_offsets(images, dx, dy, dark, grid, inputs: GridInputs) -> tuple[GridOffsets, dict]:
    """The grid offsets from the pupil model or model-free (module docstring), and the record
    of the choice: method, reason, fit quality against the noise, stage prior, and the
    estimated minus commanded offsets (px) with their 1-sigma uncertainties.

    Parameters
    ----------
    images : ndarray, shape (M*M, h, w)
        The dark-subtracted mean grid images (ADU).
    dx, dy : ndarray, shape (M*M,)
        The commanded spot offsets (px).
    dark, grid : StepRecord, list of StepRecord
        The dark step and the grid steps (for the noise and the lamp's read-back).
    inputs : GridInputs
        ``registration``: ``auto`` (the default of every procedure) uses the pupil model only
        when its fit reaches the noise, else the model-free one; ``pupil`` registers with the
        pupil model (the fit quality and the model-free estimate are recorded beside it, and a
        fit that misses the noise is flagged).

    Returns
    -------
    offsets : GridOffsets
        The registered offsets (px).
    record : dict
        The section's ``offset_registration``.
    """
    noise, noise_source = grid_noise(
        dark, grid, inputs.noise.read_noise_adu, inputs.noise.gain_e_per_adu
    )
    regs = _both_registrations(images, dx, dy, grid, inputs, noise_source)
    quality, reason = _judge_pupil_fit(
        images, dx, dy, regs, noise, grid[0].n_frames, dark.n_frames, inputs.optics
    )
    record = regs.record
    use_pupil = quality is not None and quality["chi2_per_dof"] <= record["chi2_per_dof_limit"]
    record["outside_model"] = not use_pupil
    if inputs.registration == "pupil" and not use_pupil:
        reason = reason.removesuffix(": model-free") + (
            "; registered with the pupil model all the same (registration = pupil; "
            "-p registration=auto switches to the model-free registration)"
        )
        use_pupil = True
    if use_pupil:
        chosen = regs.pupil
        sigma = quality["sigma_px"] if quality is not None else np.full((len(dx), 2), np.nan)
    else:
        free = regs.free
        chosen, sigma = free.offsets, np.column_stack([free.sigma_x_px, free.sigma_y_px])
    record.update(
        method="pupil-model" if use_pupil else "model-free",
        reason=reason,
        offset_error_px=np.column_stack([chosen.dx_px - dx, chosen.dy_px - dy]).tolist(),
        offset_uncertainty_px=np.asarray(sigma).tolist(),
    )
    return chosen, record


def _grid_images(steps: list[StepRecord], window_px: int):
    """The dark and grid steps of `steps`, the dark-subtracted mean grid images
    ``[M*M, window, window]`` (ADU) in a window centred on the located star, the commanded
    offsets dx, dy (px) and the window's sensor origin (col, row)."""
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
    return dark[-1], grid, images, dx, dy, [roi.col0 + c_lo, roi.row0 + r_lo]


def _grid_truth(grid, dx, dy, reference: ReferenceEpsf, record: dict) -> dict[str, Any]:
    """The grid offsets against the simulator's true ones (``truth``; {} on a real bench)."""
    if "truth_x_px" not in grid[0].camera_meta:
        return {}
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
    return truth


def reference_from_grid(
    steps: list[StepRecord], inputs: GridInputs
) -> tuple[ReferenceEpsf, dict[str, Any]]:
    """The reference ePSF from stored dark + grid steps.

    Parameters
    ----------
    steps : list of StepRecord
        The run's steps; those of role ``dark`` (the last one is used) and ``grid``.
    inputs : GridInputs
        Window, optics, stage prior, stated noise and registration rule.

    Returns
    -------
    reference : ReferenceEpsf
        Sampled every 1/M px; the offset registration (module docstring) is recorded in its
        provenance (``offset_registration``).
    truth : dict
        The offsets against the simulator's truth (px; {} on a real bench).
    """
    dark, grid, images, dx, dy, origin = _grid_images(steps, inputs.window_px)
    report_action("registering the grid")
    offsets, record = register_offsets(images, dx, dy, dark, grid, inputs)
    reference = build_reference_epsf(images, dx, dy, actual=offsets)
    reference.provenance.update(
        offset_registration=record,
        window_origin_px=origin,
        steps=[s.index for s in grid],
        dark_step=dark.index,
    )
    return reference, _grid_truth(grid, dx, dy, reference, record)


def reference_from_steps(
    steps: list[StepRecord],
    window_px: int,
    optics: PupilOptics,
    config: BenchConfig | None = None,
    read_noise_adu: float = 0.0,
    gain_e_per_adu: float = 0.0,
    registration: str = "auto",
) -> tuple[ReferenceEpsf, dict]:
    """`reference_from_grid` with its inputs given one by one (`config` for the stage prior;
    `read_noise_adu`, `gain_e_per_adu` > 0 state the noise): (reference, truth info)."""
    statement = NoiseStatement(read_noise_adu, gain_e_per_adu)
    inputs = grid_inputs(config, window_px, optics, statement, registration)
    return reference_from_grid(steps, inputs)


def _rms_px(ex: np.ndarray, ey: np.ndarray) -> float:
    """RMS over images and both axes (px)."""
    return float(np.sqrt(np.mean(ex**2 + ey**2) / 2))


def analyze_reference(proc, run) -> dict[str, Any]:
    """The results section ``reference-psf`` of `run`; the reference ePSF and its spectrum go
    to ``results/reference_epsf.npz``.

    Parameters
    ----------
    proc : ReferencePsf
        The procedure whose parameters the analysis uses (window, noise, registration).
    run : Run
        The stored run (its dark and grid steps).

    Returns
    -------
    dict
        The section as results.json holds it (`ReferencePsfResults`).
    """
    steps = list(run.steps())
    config = load_config_text(run.config_text(), f"{run.path}/config.toml")
    statement = NoiseStatement(proc.read_noise_adu, proc.gain_e_per_adu)
    inputs = grid_inputs(config, proc.window_px, bench_optics(config), statement, proc.registration)
    reference, truth = reference_from_grid(steps, inputs)
    spectrum = epsf_spectrum(reference)
    run.save_array("reference_epsf", **_arrays(reference), spectrum=spectrum.radial_power)
    prov = reference.provenance
    return ReferencePsfResults(
        oversampling=reference.oversampling,
        window_px=proc.window_px,
        centroid_px=[reference.centroid_x_px, reference.centroid_y_px],
        window_origin_px=prov["window_origin_px"],
        energy_above_nyquist=spectrum.fraction_above_nyquist,
        m_sufficient=spectrum.enough,
        recommended_m=spectrum.recommended_m,
        spectrum_slope=spectrum.slope,
        estimated_offsets_px=np.column_stack(
            [prov["dx_estimated_px"], prov["dy_estimated_px"]]
        ).tolist(),
        commanded_offsets_px=np.column_stack(
            [prov["dx_commanded_px"], prov["dy_commanded_px"]]
        ).tolist(),
        flux_relative=prov["relative_flux"],
        flux_adu=reference.flux_adu,
        offset_registration=prov["offset_registration"],
        truth=ReferenceTruth(**truth) if truth else None,
    ).to_json()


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
