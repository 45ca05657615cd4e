"""The S-curve analysis: dark-subtracted position windows, every algorithm's S-curve against
the commanded (and, on a simulator, the true) spot positions, the default algorithm chosen by
evidence, the Cramer-Rao bound and the uncertainty budgets (see the package docstring)."""

from __future__ import annotations

from typing import Any

import numpy as np

from procedures.budgets import scurve_uncertainty, temperatures_c
from procedures.centroiding import bench_centroider, bench_optics, epsf_model_order
from procedures.noise_rule import NoiseStatement, ResolvedNoise, resolve_noise
from procedures.progress import report_action
from procedures.reference_psf import load_reference, reference_from_steps
from station.analysis.centroid import NoiseModel, fit_sine_compensation
from station.analysis.cramer_rao import pooled_bound_px, scan_bounds_px
from station.analysis.linear_solve import require_small
from station.analysis.noise import noise_present_fraction
from station.analysis.scurve import (
    error_stats,
    fit_scurve,
    phase_scurve,
    random_error_coverage,
    scatter_budget,
)
from station.analysis.windows import cut_position_windows, dark_over
from station.config import load_config_text
from station.errors import AnalysisError
from station.runfile import Run

from .choice import DEFAULT_ALGORITHM, default_choice, scan_evidence
from .results import CAO_SIMULATION_PX


def analyze_scurve(proc, run: Run) -> dict[str, Any]:
    """The results section ``scurve`` of `run` (parameters of `proc`)."""
    config = load_config_text(run.config_text(), f"{run.path}/config.toml")
    steps = list(run.steps())
    scan = [s for s in steps if s.meta.get("role") == "scan"]
    if not scan:
        raise AnalysisError("the run holds no scan steps")
    if proc.reference:
        reference_run = Run.open(proc.reference)
        reference = load_reference(reference_run)
        grid_steps = list(reference_run.steps())
    else:
        reference, _ = reference_from_steps(
            steps,
            proc.reference_window_px,
            bench_optics(config),
            config,
            proc.read_noise_adu,
            proc.gain_e_per_adu,
            proc.registration,
        )
        grid_steps = steps
    dark = _dark_step(steps)
    resolved = _noise_model(proc, dark, scan)
    noise = resolved.require()
    saturation = 2**config.sensor.bit_depth - 1
    names = [a.strip() for a in proc.algorithms.split(",") if a.strip()]
    commanded = np.array([s.meta["spot_offset_px"] for s in scan])
    axes = config.stage.axes
    fixed = np.eye(2) if axes.rotation_deg is not None and axes.scale is not None else None
    truth_px = _truth_positions(scan)

    windows, col0, row0, raw_max = _position_windows(scan, proc.window_px, dark)
    saturated = raw_max >= saturation
    n_pos, n_frames = len(scan), scan[0].n_frames
    phase_scan = "visit" in scan[0].meta
    grid = [s for s in grid_steps if s.meta.get("role") == "grid"]
    grid_dark = [s for s in grid_steps if s.meta.get("role") == "dark"]
    order = None
    registration = "base Noll set"
    if DEFAULT_ALGORITHM in names and grid and proc.model_order == "grow":
        n_grid, n_dark, present = grid[0].n_frames, 0, 1.0
        if grid_dark:
            dark_frames = grid_dark[-1].frames
            n_dark = len(dark_frames)
            present = noise_present_fraction([s.frames for s in grid], dark_frames, noise)
        report_action("fitting the ePSF model")
        order = epsf_model_order(config, reference, noise, n_grid, n_dark, noise_present=present)
        if not proc.reference and len(order.steps) > 1:
            # the grid was registered model-free or with the base model, which lacks the
            # terms the data asked for: once more with the grown model
            again, _ = reference_from_steps(
                steps, proc.reference_window_px, order.model.optics, registration="pupil"
            )
            second = epsf_model_order(config, again, noise, n_grid, n_dark, order.model, present)
            if second.chi2_dof < order.chi2_dof:
                second.steps = order.steps + second.steps  # the terms came from the first
                reference, order = again, second
                registration = "grown model (second registration)"
    default, choice = default_choice(names, order)
    section: dict[str, Any] = {
        "default_algorithm": default,
        "default_choice": choice,
        "algorithms": {},
        "paper": CAO_SIMULATION_PX,
        "scan": "phase" if phase_scan else "grid",
        "positions": n_pos,
        "frames_per_position": n_frames,
        "noise_model": {
            "read_noise_adu": noise.read_noise_adu,
            "gain_e_per_adu": noise.gain_e_per_adu,
            "bias_adu": noise.bias_adu,
            "dark_level_adu": float(np.median(dark.mean_frame())),
        },
    }
    arrays: dict[str, np.ndarray] = {"true_offset_px": commanded}
    if order is not None:
        section["epsf_model_fit"] = _order_dict(order, resolved.source)
        section["epsf_model_fit"].update(
            oversampling=reference.oversampling, registered_with=registration
        )
        arrays["reference_residual"] = order.residual
        arrays["reference_residual_sigma"] = order.normalised_residual
    if truth_px is not None:
        section["truth"] = {}
        arrays["truth_px"] = truth_px
    if phase_scan:
        node, phase = phase_nodes(scan)
        stage_px = _stage_accuracy_px(config)
        section["phase"] = {
            "nodes": int(node.max()) + 1,
            "visits_per_node": int(np.bincount(node).min()),
            "stage_accuracy_stated_px": stage_px,
        }
    means: dict[str, np.ndarray] = {}  # mean centroid [n_pos, 2] px per algorithm
    for name in names:
        report_action(f"centroiding: {name}")
        options = {"model": order.model} if name == "epsf_model" and order else {}
        centroider = _centroider(name, config, reference, noise, grid_steps, proc, **options)
        result = centroider(windows, col0, row0)
        xy = np.column_stack([result.x_px, result.y_px]).reshape(n_pos, n_frames, 2)
        mean = xy.mean(axis=1)
        fit = fit_scurve(commanded, mean, xy, fixed_matrix=fixed)
        section["dropped_terms"] = list(fit.dropped_terms)  # the scan's, every algorithm's
        stats = fit.stats.to_dict()
        sigmas = np.column_stack([result.sigma_x_px, result.sigma_y_px])
        sigmas = sigmas.reshape(n_pos, n_frames, 2)
        stats.update(
            rotation_deg=fit.rotation_deg,
            scale=fit.scale,
            bad_windows=int((~result.ok | saturated).sum()),
            stated_random_x_px=_nanmedian(sigmas[..., 0]),
            stated_random_y_px=_nanmedian(sigmas[..., 1]),
            **_frame_kurtosis(xy),
        )
        section["algorithms"][name] = stats
        arrays[f"err_{name}"] = fit.errors_px
        if phase_scan:
            curve = phase_scurve(node, phase, fit.errors_px)
            stats.update(_phase_stats(curve, stats, n_frames, stage_px))
            arrays["phase_px"] = curve.phase_px
            arrays[f"phase_err_{name}"] = curve.errors_px
            arrays[f"phase_sigma_{name}"] = curve.sigma_px
        if truth_px is not None:
            errors = mean - truth_px
            require_small(f"{name}'s S-curve error against the true spot positions", errors)
            section["truth"][name] = error_stats(errors, xy).to_dict()
            section["truth"][name]["random_coverage"] = random_error_coverage(xy, sigmas)
            arrays[f"truth_err_{name}"] = errors
            if phase_scan:
                curve = phase_scurve(node, phase, errors)
                truth_stats = section["truth"][name]
                truth_stats.update(_phase_stats(curve, truth_stats, n_frames, None))
                arrays[f"truth_phase_err_{name}"] = curve.errors_px
        means[name] = mean
    scurves = {n: arrays[f"phase_err_{n}" if phase_scan else f"err_{n}"] for n in names}
    default, choice = scan_evidence(default, choice, scurves)
    section["default_algorithm"], section["default_choice"] = default, choice
    section["cramer_rao"] = _cramer_rao(
        reference, windows, col0, row0, means[default], noise, n_frames
    )
    for stats in section["algorithms"].values():
        stats.update(_crb_ratios(stats, section["cramer_rao"]))
    section["uncertainty"] = scurve_uncertainty(
        section["algorithms"], n_pos, n_frames, config, run.header, temperatures_c(scan)
    )
    if "offset_registration" in reference.provenance:
        section["reference_registration"] = reference.provenance["offset_registration"]
    run.save_array("scurve", **arrays)
    return section


def _noise_model(proc, dark, scan) -> ResolvedNoise:
    """Pixel noise (ADU) of the dark-subtracted scan frames by the one noise rule
    (`procedures.noise_rule`): read noise and gain stated (`proc.read_noise_adu`,
    `proc.gain_e_per_adu` > 0) or estimated from the raw dark and scan frames, bias 0 (the
    dark's mean, bias and dark current, is subtracted from every frame). A noise-free
    simulated bench has no noise to estimate: state both to compare it with a noisy run."""
    return resolve_noise(
        NoiseStatement(proc.read_noise_adu, proc.gain_e_per_adu),
        dark.frames,
        [s.frames for s in scan],
        "scan frames",
        bias_adu=0.0,
    )


def _cramer_rao(reference, windows, col0, row0, xy_px, noise: NoiseModel, n_frames: int) -> dict:
    """Cramer-Rao bound (px) of one frame's position from the run's estimated reference ePSF
    (key ``cramer_rao``): per scan position from its mean dark-subtracted window (flux and
    background fitted), at the default algorithm's mean position, with the run's noise model and
    flux and background free; pooled over positions like the random error (root mean square of
    the per-position bounds). A bound that cannot be computed is recorded as ``error``."""
    n_pos = len(xy_px)
    mean_windows = windows.reshape(n_pos, n_frames, *windows.shape[1:]).mean(axis=1)
    try:
        per_position = scan_bounds_px(
            reference,
            mean_windows,
            col0[::n_frames],
            row0[::n_frames],
            xy_px,
            noise.read_noise_adu,
            noise.gain_e_per_adu,
        )
    except AnalysisError as exc:
        return {"error": str(exc), "from": "estimated reference ePSF"}
    sigma = per_position["sigma_px"]
    pooled = pooled_bound_px(sigma)
    return {
        "sigma_x_px": float(pooled[0]),
        "sigma_y_px": float(pooled[1]),
        "from": "estimated reference ePSF",
        "pooling": "root mean square over positions",
        "positions": int(np.isfinite(sigma[:, 0]).sum()),
        "flux_adu": float(np.nanmedian(per_position["flux_adu"])),
        "background_adu": float(np.nanmedian(per_position["background_adu"])),
        "read_noise_adu": noise.read_noise_adu,
        "gain_e_per_adu": noise.gain_e_per_adu,
    }


def _crb_ratios(stats: dict, bound: dict) -> dict[str, float | None]:
    """Random error over the bound per axis; None where either is missing or the random error is
    0 (identical frames: a noise-free render)."""
    out: dict[str, float | None] = {}
    for axis in "xy":
        random, sigma = stats.get(f"random_{axis}_px"), bound.get(f"sigma_{axis}_px")
        ok = random is not None and sigma is not None and np.isfinite(random) and random > 0
        out[f"crb_ratio_{axis}"] = float(random / sigma) if ok and sigma > 0 else None
    return out


def _order_dict(order, noise_source: str) -> dict[str, Any]:
    """Results of the pupil model's order selection (key ``epsf_model_fit``)."""
    return {
        "chi2": order.chi2,
        "dof": order.dof,
        "chi2_dof": order.chi2_dof,
        "reached_noise": order.reached_noise,
        "noise_present": order.noise_present,
        "noise": noise_source,
        "rms_residual_rel_peak": order.model.rms_residual,
        **order.terms(),
        "zernike_waves_rms": {str(j): c for j, c in order.model.zernike_waves_rms.items()},
        "fill_factor": order.model.fill_factor,
        "steps": [s.to_dict() for s in order.steps],
    }


def phase_nodes(scan) -> tuple[np.ndarray, np.ndarray]:
    """A phase scan's visits (scan steps): each one's node label ``[n]`` and the sub-pixel phase
    of its commanded offset ``[n, 2]`` px in [-0.5, 0.5)."""
    node = np.unique([s.meta["scan"] for s in scan], axis=0, return_inverse=True)[1].ravel()
    commanded = np.array([s.meta["spot_offset_px"] for s in scan], float)
    return node, (commanded + 0.5) % 1.0 - 0.5


def _stage_accuracy_px(config) -> float | None:
    """The stage's stated accuracy (`[stage] accuracy_um` / `accuracy_urad`, 1 sigma) as a spot
    displacement in px; None if the config does not state it."""
    stage, sensor = config.stage, config.sensor
    if config.bench.mount == "detector":
        if stage.accuracy_um is None:
            return None
        return stage.accuracy_um * (stage.axes.scale or 1.0) / sensor.pixel_pitch_um
    if stage.accuracy_urad is None:
        return None
    return stage.accuracy_urad * 1e-6 * sensor.focal_length_mm * 1e3 / sensor.pixel_pitch_um


def _phase_stats(curve, stats: dict, n_frames: int, stage_px: float | None) -> dict[str, Any]:
    """The phase S-curve's statistics (px) replacing the per-visit ones, and the split of one
    visit's scatter into stage, noise and the rest."""
    noise = np.array([stats["random_x_px"], stats["random_y_px"]]) / np.sqrt(n_frames)
    out: dict[str, Any] = {}
    for k, axis in enumerate("xy"):
        out[f"rms_{axis}_px"] = float(curve.rms_px[k])
        out[f"pv_{axis}_px"] = float(curve.pv_px[k])
        out[f"rms_debiased_{axis}_px"] = float(curve.rms_debiased_px[k])
        out[f"node_sigma_{axis}_px"] = float(np.median(curve.sigma_px[:, k]))
    out["scatter"] = scatter_budget(curve, stage_px, noise)
    return out


def _dark_step(steps):
    """The last dark step of `steps`; `AnalysisError` if there is none."""
    dark = [s for s in steps if s.meta.get("role") == "dark"]
    if not dark:
        raise AnalysisError(
            "the run holds no dark step: the S-curve frames are dark-subtracted; take a dark "
            "(shutter closed, same readout window) or import one with role 'dark'"
        )
    return dark[-1]


def _position_windows(steps, window_px: int, dark):
    """Dark-subtracted windows of every frame of `steps`, one window per step (position).
    Returns (windows, col0, row0, raw_max_adu) over all frames, steps in order."""
    dark_mean = dark.mean_frame()
    parts = [
        cut_position_windows(
            s.frames,
            s.roi.col0,
            s.roi.row0,
            window_px,
            dark_over(dark_mean, dark.roi.col0, dark.roi.row0, s.roi),
        )
        for s in steps
    ]
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(4))


def _truth_positions(scan) -> np.ndarray | None:
    """Mean true spot position per scan step (simulated bench only)."""
    if "truth_x_px" not in scan[0].camera_meta:
        return None
    return np.array(
        [[np.mean(s.camera_meta["truth_x_px"]), np.mean(s.camera_meta["truth_y_px"])] for s in scan]
    )


def _frame_kurtosis(frames_px: np.ndarray) -> dict[str, float | None]:
    """Kurtosis (normal: 3) per axis of the frames' deviations from their position's mean,
    pooled over positions (``[n, f, 2]`` px); the random error's budget needs it. None without
    two frames or a finite scatter."""
    deviation = frames_px - frames_px.mean(axis=1, keepdims=True)
    out: dict[str, float | None] = {}
    for k, axis in enumerate("xy"):
        d = deviation[..., k][np.isfinite(deviation[..., k])]
        m2 = float(np.mean(d**2)) if frames_px.shape[1] > 1 and d.size else 0.0
        out[f"random_kurtosis_{axis}"] = float(np.mean(d**4) / m2**2) if m2 > 0 else None
    return out


def _nanmedian(values: np.ndarray) -> float | None:
    """Median of the finite values, None when there are none (an algorithm without sigmas)."""
    finite = values[np.isfinite(values)]
    return float(np.median(finite)) if finite.size else None


def _centroider(name: str, config, reference, noise: NoiseModel, grid_steps, proc, **options):
    """Build one algorithm (``options`` to `bench_centroider`); cog_sine is calibrated on the
    reference grid, never on the scan."""
    if name != "cog_sine":
        return bench_centroider(name, config, reference, noise, **options)
    grid = [s for s in grid_steps if s.meta.get("role") == "grid"]
    if not grid:
        raise AnalysisError("cog_sine needs the reference grid steps to fit its sine model")
    dark = _dark_step(grid_steps)
    base = bench_centroider("cog_threshold", config, noise=noise)
    measured, true = [], []
    prov = reference.provenance
    star_x = prov["window_origin_px"][0] + prov["star_x_px"] + reference.centroid_x_px
    star_y = prov["window_origin_px"][1] + prov["star_y_px"] + reference.centroid_y_px
    dx_est = prov.get("dx_estimated_px", prov["dx_commanded_px"])
    dy_est = prov.get("dy_estimated_px", prov["dy_commanded_px"])
    for k, step in enumerate(grid):
        windows, c0, r0, _ = _position_windows([step], proc.window_px, dark)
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
