"""The S-curve analysis: dark-subtracted position windows, every algorithm's S-curve against
the commanded (and, on a simulator, the true) spot positions, the default algorithm chosen by
evidence, the Cramer-Rao bound and the uncertainty budgets (see the package docstring)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from procedures.budgets import scurve_uncertainty, temperatures_c
from procedures.centroiding import bench_centroider, bench_optics, epsf_model_order
from procedures.noise_rule import NoiseStatement, ResolvedNoise, resolve_noise
from procedures.progress import report_action
from procedures.reference_psf import GridInputs, grid_inputs, load_reference, reference_from_grid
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
from station.config import BenchConfig, load_config_text
from station.errors import AnalysisError
from station.runfile import Run

from .choice import DEFAULT_ALGORITHM, default_choice, scan_evidence
from .dark import DarkResidual, dark_random_spread
from .results import (
    CAO_SIMULATION_PX,
    AlgorithmFigures,
    NoiseFigures,
    PhaseScan,
    ScurveResults,
    TruthFigures,
)


@dataclass(frozen=True)
class ScurveInputs:
    """What the S-curve analysis needs from the config and the procedure, read once
    (`scurve_inputs`) and handed down; no step below goes back to the config.

    `algorithms`: the algorithms asked for; `window_px`: the centroid window; `grid`: the
    run's own reference grid (`procedures.reference_psf.GridInputs`: its window, the optics the
    config states, the stage prior, the stated noise, the registration rule); `noise`: the
    stated noise of the scan; `saturation_adu`: the sensor's full scale; `fixed_mapping`: the
    stage-to-detector matrix where the config fixes its rotation and scale (None: fitted);
    `stage_accuracy_px`: the stage's stated 1-sigma accuracy as a spot displacement (None: not
    stated); `grow_model`: grow the pupil model's order from the data; `external_reference`:
    the reference-psf run to use ("" : the run's own grid); `budget_config`: the bench config,
    read only by the uncertainty budget (`procedures.budgets.scurve_uncertainty`).
    """

    algorithms: tuple[str, ...]
    window_px: int
    grid: GridInputs
    noise: NoiseStatement
    saturation_adu: int
    fixed_mapping: np.ndarray | None
    stage_accuracy_px: float | None
    grow_model: bool
    external_reference: str
    budget_config: BenchConfig


def scurve_inputs(proc, config: BenchConfig) -> ScurveInputs:
    """The analysis inputs, read once from the procedure's parameters and the bench config.

    Parameters
    ----------
    proc : Scurve
        The procedure (its parameters: algorithms, windows, noise, registration, model order).
    config : BenchConfig
        The run's bench config (sensor optics and bit depth, stage axes and accuracy).

    Returns
    -------
    ScurveInputs
    """
    axes = config.stage.axes
    fixed = axes.rotation_deg is not None and axes.scale is not None
    statement = NoiseStatement(proc.read_noise_adu, proc.gain_e_per_adu)
    optics = bench_optics(config)
    return ScurveInputs(
        algorithms=tuple(proc.algorithms),
        window_px=proc.window_px,
        grid=grid_inputs(
            config, proc.reference.window_px, optics, statement, proc.reference.registration
        ),
        noise=statement,
        saturation_adu=2**config.sensor.bit_depth - 1,
        fixed_mapping=np.eye(2) if fixed else None,
        stage_accuracy_px=_stage_accuracy_px(config),
        grow_model=proc.model_order == "grow",
        external_reference=proc.reference.run,
        budget_config=config,
    )


@dataclass
class ScanData:
    """The scan's frames as the algorithms read them: dark-subtracted windows of every frame
    ``[n_pos * n_frames, w, w]`` (ADU) with their sensor origins, which frames saturated, the
    commanded offsets ``[n_pos, 2]`` px, the simulator's true positions (None on a real bench),
    and a phase scan's node label and sub-pixel phase per visit (None on a grid scan)."""

    windows: np.ndarray
    col0: np.ndarray
    row0: np.ndarray
    saturated: np.ndarray
    commanded_px: np.ndarray
    truth_px: np.ndarray | None
    n_pos: int
    n_frames: int
    node: np.ndarray | None = None
    phase_px: np.ndarray | None = None
    dark: DarkResidual | None = None


def _scan_data(scan, dark, inputs: ScurveInputs) -> ScanData:
    windows, col0, row0, raw_max = _position_windows(scan, inputs.window_px, dark)
    data = ScanData(
        windows,
        col0,
        row0,
        raw_max >= inputs.saturation_adu,
        np.array([s.meta["spot_offset_px"] for s in scan]),
        _truth_positions(scan),
        len(scan),
        scan[0].n_frames,
    )
    if "visit" in scan[0].meta:
        data.node, data.phase_px = phase_nodes(scan)
    data.dark = DarkResidual.of(dark)
    return data


def _reference(steps, inputs: ScurveInputs):
    """The reference ePSF and the steps of its grid: the external reference-psf run's, or the
    run's own grid's."""
    if inputs.external_reference:
        reference_run = Run.open(inputs.external_reference)
        return load_reference(reference_run), list(reference_run.steps())
    reference, _ = reference_from_grid(steps, inputs.grid)
    return reference, steps


@dataclass
class ModelFit:
    """The pupil model's order selection on the reference grid (None: not run), the reference
    it was fitted to, and with which model the grid was registered."""

    order: Any
    reference: Any
    registered_with: str = "base Noll set"


def _grow_model(steps, grid_steps, reference, noise: NoiseModel, inputs: ScurveInputs) -> ModelFit:
    """epsf_model's pupil model grown from the reference grid until its fit reaches the noise
    (`procedures.centroiding.epsf_model_order`); when terms were added and the grid is the
    run's own, it is registered once more with the grown model and that reference kept if its
    fit is closer to the noise."""
    grid = [s for s in grid_steps if s.meta.get("role") == "grid"]
    if DEFAULT_ALGORITHM not in inputs.algorithms or not grid or not inputs.grow_model:
        return ModelFit(None, reference)
    grid_dark = [s for s in grid_steps if s.meta.get("role") == "dark"]
    n_grid, n_dark, present = grid[0].n_frames, 0, 1.0
    if grid_dark:
        dark_frames = grid_dark[-1].frames
        n_dark = len(dark_frames)
        present = noise_present_fraction([s.frames for s in grid], dark_frames, noise)
    report_action("fitting the ePSF model")
    optics = inputs.grid.optics
    order = epsf_model_order(optics, reference, noise, n_grid, n_dark, noise_present=present)
    if inputs.external_reference or len(order.steps) <= 1:
        return ModelFit(order, reference)
    # the grid was registered model-free or with the base model, which lacks the terms the data
    # asked for: once more with the grown model (as the station has always done it: without
    # the stage prior and the stated noise of the first registration)
    again_inputs = GridInputs(inputs.grid.window_px, order.model.optics, registration="pupil")
    again, _ = reference_from_grid(steps, again_inputs)
    second = epsf_model_order(optics, again, noise, n_grid, n_dark, order.model, present)
    if second.chi2_dof < order.chi2_dof:
        second.steps = order.steps + second.steps  # the terms came from the first
        return ModelFit(second, again, "grown model (second registration)")
    return ModelFit(order, reference)


def _score_algorithm(name, centroider, data: ScanData, inputs: ScurveInputs, arrays: dict):
    """One algorithm's S-curve: its row (commanded-scored), its truth row (None on a real
    bench), the mean centroid per position ``[n_pos, 2]`` px and the fit's dropped terms; its
    arrays (``err_``, ``phase_err_``, ``truth_err_`` ...) go into `arrays`."""
    report_action(f"centroiding: {name}")
    result = centroider(data.windows, data.col0, data.row0)
    xy = np.column_stack([result.x_px, result.y_px]).reshape(data.n_pos, data.n_frames, 2)
    mean = xy.mean(axis=1)
    fit = fit_scurve(data.commanded_px, mean, xy, fixed_matrix=inputs.fixed_mapping)
    stats = fit.stats.to_dict()
    sigmas = np.column_stack([result.sigma_x_px, result.sigma_y_px])
    sigmas = sigmas.reshape(data.n_pos, data.n_frames, 2)
    stats.update(
        rotation_deg=fit.rotation_deg,
        scale=fit.scale,
        bad_windows=int((~result.ok | data.saturated).sum()),
        constrained_fits=None if result.constrained is None else int(result.constrained.sum()),
        stated_random_x_px=_nanmedian(sigmas[..., 0]),
        stated_random_y_px=_nanmedian(sigmas[..., 1]),
        **_frame_kurtosis(xy),
        **dark_random_spread(centroider, data),
    )
    arrays[f"err_{name}"] = fit.errors_px
    if data.node is not None:
        curve = phase_scurve(data.node, data.phase_px, fit.errors_px)
        stats.update(_phase_stats(curve, stats, data.n_frames, inputs.stage_accuracy_px))
        arrays["phase_px"] = curve.phase_px
        arrays[f"phase_err_{name}"] = curve.errors_px
        arrays[f"phase_sigma_{name}"] = curve.sigma_px
    truth = None
    if data.truth_px is not None:
        errors = mean - data.truth_px
        require_small(f"{name}'s S-curve error against the true spot positions", errors)
        truth = error_stats(errors, xy).to_dict()
        truth["random_coverage"] = random_error_coverage(xy, sigmas)
        arrays[f"truth_err_{name}"] = errors
        if data.node is not None:
            curve = phase_scurve(data.node, data.phase_px, errors)
            truth.update(_phase_stats(curve, truth, data.n_frames, None))
            arrays[f"truth_phase_err_{name}"] = curve.errors_px
    row = AlgorithmFigures.from_json(stats)
    return row, None if truth is None else TruthFigures.from_json(truth), mean, fit.dropped_terms


def _results_frame(data: ScanData, noise: NoiseModel, dark, fit: ModelFit, source: str, inputs):
    """The section before any algorithm is scored: scan layout, noise model, the pupil model's
    fit (``epsf_model_fit``) and the phase scan's layout."""
    res = ScurveResults(
        paper=dict(CAO_SIMULATION_PX),
        scan="grid" if data.node is None else "phase",
        positions=data.n_pos,
        frames_per_position=data.n_frames,
        noise_model=NoiseFigures(
            noise.read_noise_adu,
            noise.gain_e_per_adu,
            noise.bias_adu,
            float(np.median(dark.mean_frame())),
        ),
        truth=None if data.truth_px is None else {},
    )
    if fit.order is not None:
        res.epsf_model_fit = _order_dict(fit.order, source)
        res.epsf_model_fit.update(
            oversampling=fit.reference.oversampling, registered_with=fit.registered_with
        )
    if data.node is not None:
        res.phase = PhaseScan(
            int(data.node.max()) + 1, int(np.bincount(data.node).min()), inputs.stage_accuracy_px
        )
    return res


def analyze_scurve(proc, run: Run) -> dict[str, Any]:
    """The results section ``scurve`` of `run` (package docstring).

    Parameters
    ----------
    proc : Scurve
        The procedure whose parameters the analysis uses.
    run : Run
        The stored run (its scan, dark and, without an external reference, grid steps); the
        arrays go to ``results/scurve.npz``.

    Returns
    -------
    dict
        The section as results.json holds it (`procedures.scurve.results.ScurveResults`).
    """
    inputs = scurve_inputs(proc, load_config_text(run.config_text(), f"{run.path}/config.toml"))
    steps = list(run.steps())
    scan = [s for s in steps if s.meta.get("role") == "scan"]
    if not scan:
        raise AnalysisError("the run holds no scan steps")
    reference, grid_steps = _reference(steps, inputs)
    dark = _dark_step(steps)
    resolved = scan_noise(inputs.noise, dark, scan)
    noise = resolved.require()
    data = _scan_data(scan, dark, inputs)
    fit = _grow_model(steps, grid_steps, reference, noise, inputs)
    reference = fit.reference
    default, choice = default_choice(list(inputs.algorithms), fit.order)
    res = _results_frame(data, noise, dark, fit, resolved.source, inputs)
    arrays: dict[str, np.ndarray] = {"true_offset_px": data.commanded_px}
    if fit.order is not None:
        arrays["reference_residual"] = fit.order.residual
        arrays["reference_residual_sigma"] = fit.order.normalised_residual
    if data.truth_px is not None:
        arrays["truth_px"] = data.truth_px
    means: dict[str, np.ndarray] = {}  # mean centroid [n_pos, 2] px per algorithm
    for name in inputs.algorithms:
        options = {"model": fit.order.model} if name == "epsf_model" and fit.order else {}
        centroider = _centroider(name, inputs, reference, noise, grid_steps, **options)
        row, truth, means[name], dropped = _score_algorithm(name, centroider, data, inputs, arrays)
        res.algorithms[name] = row
        res.dropped_terms = list(dropped)  # the scan's, every algorithm's
        if truth is not None:
            res.truth[name] = truth
    phase = data.node is not None
    scurves = {n: arrays[f"phase_err_{n}" if phase else f"err_{n}"] for n in inputs.algorithms}
    res.default_algorithm, res.default_choice = scan_evidence(default, choice, scurves)
    res.cramer_rao = _cramer_rao(reference, data, means[res.default_algorithm], noise)
    for row in res.algorithms.values():
        row.crb_ratio_x, row.crb_ratio_y = _crb_ratios(row, res.cramer_rao)
    res.uncertainty = scurve_uncertainty(
        {k: v.to_json() for k, v in res.algorithms.items()},
        data.n_pos,
        data.n_frames,
        inputs.budget_config,
        run.header,
        temperatures_c(scan),
    )
    if "offset_registration" in reference.provenance:
        res.reference_registration = reference.provenance["offset_registration"]
    run.save_array("scurve", **arrays)
    return res.to_json()


def scan_noise(statement: NoiseStatement, dark, scan) -> ResolvedNoise:
    """Pixel noise (ADU) of the dark-subtracted scan frames by the one noise rule
    (`procedures.noise_rule`): read noise and gain stated (> 0) or estimated from the raw dark
    and scan frames, bias 0 (the dark's mean, bias and dark current, is subtracted from every
    frame). A noise-free simulated bench has no noise to estimate: state both to compare it
    with a noisy run.

    Parameters
    ----------
    statement : NoiseStatement
        The stated read noise (ADU) and gain (e-/ADU).
    dark : StepRecord
        The run's dark step.
    scan : list of StepRecord
        The scan steps (their frames give the photon transfer).

    Returns
    -------
    ResolvedNoise
        The model, its source label (``stated``, ``partly stated``, ``estimated``, ``none``).
    """
    return resolve_noise(
        statement, dark.frames, [s.frames for s in scan], "scan frames", bias_adu=0.0
    )


def _cramer_rao(reference, data: ScanData, xy_px, noise: NoiseModel) -> dict:
    """Cramer-Rao bound (px) of one frame's position from the run's estimated reference ePSF
    (key ``cramer_rao``): per scan position from its mean dark-subtracted window (flux and
    background fitted), at the default algorithm's mean position, with the run's noise model and
    flux and background free; pooled over positions like the random error (root mean square of
    the per-position bounds). A bound that cannot be computed is recorded as ``error``."""
    n_pos, n_frames, windows = len(xy_px), data.n_frames, data.windows
    mean_windows = windows.reshape(n_pos, n_frames, *windows.shape[1:]).mean(axis=1)
    try:
        per_position = scan_bounds_px(
            reference,
            mean_windows,
            data.col0[::n_frames],
            data.row0[::n_frames],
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


def _crb_ratios(row: AlgorithmFigures, bound: dict) -> tuple[float | None, float | None]:
    """Random error over the bound (x, y); None where either is missing or the random error is
    0 (identical frames: a noise-free render)."""
    out: list[float | None] = []
    for random, sigma in (
        (row.random_x_px, bound.get("sigma_x_px")),
        (row.random_y_px, bound.get("sigma_y_px")),
    ):
        ok = random is not None and sigma is not None and np.isfinite(random) and random > 0
        out.append(float(random / sigma) if ok and sigma > 0 else None)
    return out[0], out[1]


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
    """A phase scan's visits: each one's node and the sub-pixel phase of its commanded offset.

    Parameters
    ----------
    scan : list of StepRecord
        The scan steps (role ``scan``, with ``meta["scan"]`` and ``meta["spot_offset_px"]``).

    Returns
    -------
    node : ndarray of int, shape (n,)
        The node label of each visit (0 .. nodes - 1).
    phase_px : ndarray, shape (n, 2)
        The sub-pixel phase (x, y) of each visit's commanded offset, px in [-0.5, 0.5).
    """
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


def _centroider(
    name: str, inputs: ScurveInputs, reference, noise: NoiseModel, grid_steps, **options
):
    """Build one algorithm (``options`` to `bench_centroider`); cog_sine is calibrated on the
    reference grid, never on the scan."""
    optics = inputs.grid.optics
    if name != "cog_sine":
        return bench_centroider(name, optics, reference, noise, **options)
    grid = [s for s in grid_steps if s.meta.get("role") == "grid"]
    if not grid:
        raise AnalysisError("cog_sine needs the reference grid steps to fit its sine model")
    dark = _dark_step(grid_steps)
    base = bench_centroider("cog_threshold", optics, noise=noise)
    measured, true = [], []
    prov = reference.provenance
    star_x = prov["window_origin_px"][0] + prov["star_x_px"] + reference.centroid_x_px
    star_y = prov["window_origin_px"][1] + prov["star_y_px"] + reference.centroid_y_px
    dx_est = prov.get("dx_estimated_px", prov["dx_commanded_px"])
    dy_est = prov.get("dy_estimated_px", prov["dy_commanded_px"])
    for k, step in enumerate(grid):
        windows, c0, r0, _ = _position_windows([step], inputs.window_px, dark)
        result = base(windows, c0, r0)
        measured.append([result.x_px.mean(), result.y_px.mean()])
        true.append([star_x + dx_est[k], star_y + dy_est[k]])
    measured, true = np.array(measured), np.array(true)
    return bench_centroider(
        "cog_sine",
        optics,
        noise=noise,
        compensation_x=fit_sine_compensation(true[:, 0], measured[:, 0]),
        compensation_y=fit_sine_compensation(true[:, 1], measured[:, 1]),
    )
