"""S-curve procedure: systematic centroid error against sub-pixel position, per algorithm.

By default (``scan = phase``) the scan reads below the stage's accuracy: sub-pixel phase nodes
`step_px` apart over one pixel (default 0.1 px: 10 x 10 nodes), each visited by a fresh move on
every pixel of a `phase_pixels` x `phase_pixels` block (default 4 x 4: 1600 visits, 20 frames
each), in a shuffled order. A node's error is the mean over its visits, so the stage's error per
move averages down by sqrt(visits) and an error that depends on the stage position does not line
up with the phase; the visits' scatter about their node measures the stage, and is compared with
the stated `[stage] accuracy_um` (`accuracy_urad`). ``scan = grid`` scans the spot once over a
grid (0.1 px steps, 2 px along x and 1 px along y: 21 x 11 = 231 positions), whose
commanded-scored figures hold the stage's error of every move.

Every frame is dark-subtracted (the mean of the run's dark frames, bias and dark current
included). One centroid window per scan position (visit), centred on the brightest pixel of the
position's mean frame, serves every frame of that position
(`station.analysis.windows.cut_position_windows`). Every algorithm's error is computed against the
commanded displacement, fitting the unknown constant offset (and the stage-to-detector
rotation and scale where the config leaves them open) jointly with pixel-period harmonics
(`station.analysis.scurve`). On a simulated bench the same figures are also scored against
the simulator's true spot positions (key ``truth``).

The reference ePSF comes from ``reference.run`` (a reference-psf run; `--reference RUN`) or, by
default, is built in this run first from its own M x M grid (the ``reference.*`` parameters,
`procedures.reference_psf.params.ReferenceGrid`).

Default algorithm, chosen by evidence (``model_order = grow``, the default): `epsf_model` when
its pupil model, its order grown from the data, fits the reference grid to the noise (chi2/dof
within 4 sigma of 1; `procedures.centroiding.epsf_model_order`); otherwise the model-free
`resampling`, with a warning. The noise is the one stated with `read_noise_adu` and
`gain_e_per_adu` where both are given (needed on a noise-free simulated bench), otherwise
estimated; key ``epsf_model_fit.noise`` says which. The grid is registered first with the base
model or model-free (`procedures.reference_psf`); when the model grew, the run's own grid is
registered once more with the grown model and that second reference kept if its fit is closer
to the noise (``epsf_model_fit.registered_with``). ``model_order = fixed`` keeps the base Noll
set and `epsf_model` as the prior choice, unchecked. Then the scan itself is heard: another
algorithm whose commanded-scored S-curve is smaller by more than `EVIDENCE_SIGMA` standard
errors (a paired comparison on the same frames; `_scan_evidence`) becomes the default, and
``default_choice.scan_evidence`` records the comparison.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from procedures.base import Group, Param, Procedure
from procedures.budgets import scurve_uncertainty, temperatures_c
from procedures.centroiding import (
    algorithm_problems,
    bench_centroider,
    bench_optics,
    epsf_model_order,
)
from procedures.progress import report_action
from procedures.reference_psf import (
    ReferencePsf,
    grid_pose,
    home_pose,
    load_reference,
    reference_from_steps,
    reference_plan,
)
from procedures.reference_psf.params import ReferenceGrid
from procedures.steps import Acquire
from station.analysis.centroid import NoiseModel, fit_sine_compensation
from station.analysis.centroiders import ALGORITHMS
from station.analysis.coverage import Quantity
from station.analysis.cramer_rao import pooled_bound_px, scan_bounds_px
from station.analysis.linear_solve import require_small
from station.analysis.noise import estimate_noise_model, noise_present_fraction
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
from station.report import sections, summary
from station.report.signoff import SCURVE_RMS_LIMIT
from station.runfile import Run

ALL_ALGORITHMS = tuple(ALGORITHMS)
DEFAULT_ALGORITHM = "epsf_model"  # when its model reaches the noise on the reference grid
FALLBACK_ALGORITHM = "resampling"  # the model-free algorithm otherwise
PAPER_RMS_PX = {"cog": 0.040, "resampling": 0.006}  # Cao et al. 2019, simulation, defocus 0.6
PHASE_ORDER_SEED = 1  # the phase scan's fixed shuffle of its visits
EVIDENCE_SIGMA = 4.0  # standard errors by which the scan must favour another default


def scored_quantities(section: dict[str, Any]) -> list[Quantity]:
    """Every algorithm's systematic RMS x / y and single-frame random error x / y (px), each with
    its budget's combined standard uncertainty u_c (``uncertainty.algorithms``).

    The systematic RMS is the commanded-scored figure the run reports, scored against the same
    run's truth-scored figure (``truth.<name>``: the same frames against the simulator's true
    spot positions, so the stage's positioning errors are out of it). The corrected RMS (the
    budget's ``systematic_rms_corrected_*``: the nodes' stated variance removed) is scored
    against the truth-scored RMS with the nodes' own variance removed (``rms_debiased``; on a
    grid scan, which has none, the truth-scored RMS). The random error reads
    the same frames' scatter either way, so the run holds no independent truth of it: it is
    scored against its mean over the study's trials (``truth = "study mean"``)."""
    budgets = section["uncertainty"]["algorithms"]
    out: list[Quantity] = []
    for name, stats in section["algorithms"].items():
        truth = section["truth"][name]
        for axis in "xy":
            budget = budgets[name][f"systematic_rms_{axis}_px"]
            out.append(
                Quantity(
                    f"{name}_systematic_rms_{axis}",
                    "px",
                    stats[f"rms_{axis}_px"] - truth[f"rms_{axis}_px"],
                    budget["combined_standard_uncertainty"],
                    stats[f"rms_{axis}_px"],
                )
            )
        for axis in "xy":
            budget = budgets[name].get(f"systematic_rms_corrected_{axis}_px")
            if budget is None:  # a run analysed before the corrected RMS had a budget
                continue
            true_rms = truth.get(f"rms_debiased_{axis}_px", truth[f"rms_{axis}_px"])
            out.append(
                Quantity(
                    f"{name}_systematic_rms_corrected_{axis}",
                    "px",
                    budget["value"] - true_rms,
                    budget["combined_standard_uncertainty"],
                    budget["value"],
                )
            )
        for axis in "xy":
            budget = budgets[name].get(f"random_{axis}_px")
            if budget is None:  # no random error (a single frame per position)
                continue
            out.append(
                Quantity(
                    f"{name}_random_{axis}",
                    "px",
                    None,
                    budget["combined_standard_uncertainty"],
                    stats[f"random_{axis}_px"],
                    "study mean",
                )
            )
    return out


def trial_checks(section: dict[str, Any]) -> dict[str, Any]:
    """The run's own consistency checks, per algorithm: ``<name>.stage_consistent`` of the phase
    scan's scatter check (does the visits' scatter agree with the stated stage + noise; None on
    a grid scan or without a stated stage accuracy), which algorithm was the default, and the
    inputs of the S-curve budgets (``budget_inputs``: each algorithm's figures and the scan
    size), so a budget can be evaluated again on the same trials."""
    checks: dict[str, Any] = {"default_algorithm": section.get("default_algorithm")}
    for name, stats in section["algorithms"].items():
        checks[f"{name}.stage_consistent"] = (stats.get("scatter") or {}).get("stage_consistent")

    def numbers(stats: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in stats.items() if isinstance(v, (int, float, dict))}

    checks["budget_inputs"] = {
        "positions": section.get("positions"),
        "frames_per_position": section.get("frames_per_position"),
        "algorithms": {name: numbers(stats) for name, stats in section["algorithms"].items()},
        "truth": {name: numbers(stats) for name, stats in (section.get("truth") or {}).items()},
    }
    return checks


class Scurve(Procedure):
    """Centroid S-curves for several algorithms (Cao et al. 2019, section 4)."""

    name = "scurve"
    title = "Centroid S-curves"
    roles = {**ReferencePsf.roles, "scan": ("spot_offset_px",)}
    report_arrays = ("scurve",)
    report_section = staticmethod(sections.scurve)
    summary_figures = staticmethod(summary.scurve_figures)
    study_scored = staticmethod(scored_quantities)
    study_checks = staticmethod(trial_checks)
    acceptance_limits = {"scurve_rms_max_px": SCURVE_RMS_LIMIT}

    step_px = Param(0.1, minimum=0.005, maximum=0.5, unit="px", help="scan step on the detector")
    span_x_px = Param(2.0, minimum=0.0, maximum=10.0, unit="px", help="grid scan: length along x")
    span_y_px = Param(1.0, minimum=0.0, maximum=10.0, unit="px", help="grid scan: length along y")
    frames_per_position = Param(
        20, minimum=2, maximum=10000, unit="frames", help="frames at each scan position"
    )
    window_px = Param(
        5, minimum=3, maximum=15, unit="px", stage="analysis", help="centroid window size"
    )
    algorithms = Param(
        ALL_ALGORITHMS,
        min_items=1,
        check=algorithm_problems,
        stage="analysis",
        help="centroid algorithms (a list: TOML array or comma list)",
    )
    reference = Group(ReferenceGrid, help="the reference grid, or reference.run to use one")
    dark_frames = Param(20, minimum=1, maximum=10000, unit="frames", help="dark frames")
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
        help="fixed conversion gain; 0: from the scan frames",
    )
    model_order = Param(
        "grow",
        choices=("fixed", "grow"),
        stage="analysis",
        help="epsf_model's pupil model: grow (terms added from the data until the fit reaches "
        "the noise; the default algorithm then chosen by that evidence, resampling when the "
        "model cannot represent the data) or fixed (the base Noll set, epsf_model unchecked)",
    )
    scan = Param(
        "phase",
        choices=("grid", "phase"),
        help="phase (default): sub-pixel phases step_px apart over one pixel, each visited by a "
        "fresh move on every pixel of a phase_pixels x phase_pixels block, in a shuffled order "
        "(stage errors average out); grid: each position of span_x x span_y once",
    )
    phase_pixels = Param(
        4, minimum=2, maximum=6, unit="px", help="phase scan: pixels per axis visited per phase"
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

    def phase_visits(self) -> list[tuple[int, int, int, int, float, float]]:
        """Phase-scan visits (i, j, kx, ky, dx_px, dy_px) in acquisition order.

        Node (i, j) is the sub-pixel phase (-0.5 + (i + 1/2) / n, -0.5 + (j + 1/2) / n) px,
        n = round(1 / step_px), i, j < n: no node sits on a half-pixel position, where the
        window's centre pixel would depend on the stage error. It is visited at (kx + phase_x,
        ky + phase_y) for every pixel offset kx, ky in range(phase_pixels) - phase_pixels // 2,
        relative to the start position. The order is a fixed pseudo-random permutation, so
        neighbouring visits are on different pixels and phases and neither drift nor a stage
        error that depends on the position lines up with the phase.
        """
        n = max(int(round(1.0 / self.step_px)), 2)
        half = self.phase_pixels // 2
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
            for ky in range(self.phase_pixels)
            for kx in range(self.phase_pixels)
        ]
        order = np.random.default_rng(PHASE_ORDER_SEED).permutation(len(visits))
        return [visits[k] for k in order]

    def plan(self, bench):
        base = home_pose(bench, None, None)
        # With an external reference the run only locates the star and takes a dark.
        roi, star = yield from reference_plan(
            bench,
            base,
            self.reference.steps_per_pixel,
            self.reference.frames_per_position,
            self.dark_frames,
            self.reference.window_px,
            label_prefix="" if self.reference.run else "reference ",
            grid=not self.reference.run,
        )
        if self.scan == "phase":
            nodes = [(i, j, [kx, ky], dx, dy) for i, j, kx, ky, dx, dy in self.phase_visits()]
        else:
            nodes = [(i, j, None, dx, dy) for i, j, dx, dy in self.scan_offsets()]
        for i, j, visit, dx, dy in nodes:
            meta = {"role": "scan", "scan": [i, j], "spot_offset_px": [dx, dy]}
            if visit is not None:
                meta["visit"] = visit
            yield Acquire(
                f"scan {i},{j}" + ("" if visit is None else f" on {visit[0]},{visit[1]}"),
                pose=grid_pose(bench, base, star, dx, dy),
                frames=self.frames_per_position,
                roi=roi,
                meta=meta,
            )

    def analyze(self, run: Run) -> dict[str, Any]:
        config = load_config_text(run.config_text(), f"{run.path}/config.toml")
        steps = list(run.steps())
        scan = [s for s in steps if s.meta.get("role") == "scan"]
        if not scan:
            raise AnalysisError("the run holds no scan steps")
        if self.reference.run:
            reference_run = Run.open(self.reference.run)
            reference = load_reference(reference_run)
            grid_steps = list(reference_run.steps())
        else:
            reference, _ = reference_from_steps(
                steps,
                self.reference.window_px,
                bench_optics(config),
                config,
                self.read_noise_adu,
                self.gain_e_per_adu,
                self.reference.registration,
            )
            grid_steps = steps
        dark = _dark_step(steps)
        noise = self._noise_model(dark, scan)
        saturation = 2**config.sensor.bit_depth - 1
        names = list(self.algorithms)
        commanded = np.array([s.meta["spot_offset_px"] for s in scan])
        axes = config.stage.axes
        fixed = np.eye(2) if axes.rotation_deg is not None and axes.scale is not None else None
        truth_px = _truth_positions(scan)

        windows, col0, row0, raw_max = _position_windows(scan, self.window_px, dark)
        saturated = raw_max >= saturation
        n_pos, n_frames = len(scan), scan[0].n_frames
        phase_scan = "visit" in scan[0].meta
        grid = [s for s in grid_steps if s.meta.get("role") == "grid"]
        grid_dark = [s for s in grid_steps if s.meta.get("role") == "dark"]
        order = None
        registration = "base Noll set"
        if DEFAULT_ALGORITHM in names and grid and self.model_order == "grow":
            n_grid, n_dark, present = grid[0].n_frames, 0, 1.0
            if grid_dark:
                dark_frames = grid_dark[-1].frames
                n_dark = len(dark_frames)
                present = noise_present_fraction([s.frames for s in grid], dark_frames, noise)
            report_action("fitting the ePSF model")
            order = epsf_model_order(
                config, reference, noise, n_grid, n_dark, noise_present=present
            )
            if not self.reference.run and len(order.steps) > 1:
                # the grid was registered model-free or with the base model, which lacks the
                # terms the data asked for: once more with the grown model
                again, _ = reference_from_steps(
                    steps, self.reference.window_px, order.model.optics, registration="pupil"
                )
                second = epsf_model_order(
                    config, again, noise, n_grid, n_dark, order.model, present
                )
                if second.chi2_dof < order.chi2_dof:
                    second.steps = order.steps + second.steps  # the terms came from the first
                    reference, order = again, second
                    registration = "grown model (second registration)"
        default, choice = _default_choice(names, order)
        section: dict[str, Any] = {
            "default_algorithm": default,
            "default_choice": choice,
            "algorithms": {},
            "paper": PAPER_RMS_PX,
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
            section["epsf_model_fit"] = _order_dict(order, self._noise_source())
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
            centroider = _centroider(name, config, reference, noise, grid_steps, self, **options)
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
        default, choice = _scan_evidence(default, choice, scurves)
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

    def _noise_model(self, dark, scan) -> NoiseModel:
        """Pixel noise (ADU) of the dark-subtracted scan frames: read noise and gain estimated
        from the raw dark and scan frames, replaced by the fixed values where given (> 0), and
        bias 0 (the dark's mean, bias and dark current, is subtracted from every frame). A
        noise-free simulated bench has no noise to estimate: fix both to compare it with a
        noisy run."""
        noise = estimate_noise_model(dark.frames, [s.frames for s in scan])
        return NoiseModel(
            read_noise_adu=self.read_noise_adu or noise.read_noise_adu,
            gain_e_per_adu=self.gain_e_per_adu or noise.gain_e_per_adu,
            bias_adu=0.0,
        )

    def _noise_source(self) -> str:
        """'stated' when read noise and gain are both given as Params, 'estimated' when neither,
        'partly stated' otherwise."""
        given = (self.read_noise_adu > 0) + (self.gain_e_per_adu > 0)
        return ("estimated", "partly stated", "stated")[given]

    def live_summary(self, record) -> str:
        mean = record.mean_frame()
        return f"{record.label}: peak {mean.max():.0f} ADU"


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


def _default_choice(names: list[str], order) -> tuple[str, dict[str, Any]]:
    """The run's default algorithm and why: `DEFAULT_ALGORITHM` when its model reaches the noise
    on the reference grid, else `FALLBACK_ALGORITHM` (model-free) with a warning."""
    if order is None:
        name = DEFAULT_ALGORITHM if DEFAULT_ALGORITHM in names else names[0]
        return name, {"reason": "epsf_model not run: the first algorithm asked for"}
    scores = {"epsf_model_chi2_dof": order.chi2_dof, "dof": order.dof}
    if order.reached_noise:
        reason = (
            f"the pupil model fits the reference grid to the noise (chi2/dof "
            f"{order.chi2_dof:.3g}, {order.dof} dof)"
        )
        return DEFAULT_ALGORITHM, {"reason": reason, "scores": scores, "fallback": False}
    name = FALLBACK_ALGORITHM if FALLBACK_ALGORITHM in names else names[0]
    warning = (
        f"the pupil model cannot represent these data: chi2/dof {order.chi2_dof:.3g} at its "
        f"largest order ({order.dof} dof); the default is the model-free {name}, and "
        "epsf_model's figures are outside what its model represents"
    )
    return name, {"reason": warning, "scores": scores, "fallback": True, "warning": warning}


def phase_nodes(scan) -> tuple[np.ndarray, np.ndarray]:
    """A phase scan's visits (scan steps): each one's node label ``[n]`` and the sub-pixel phase
    of its commanded offset ``[n, 2]`` px in [-0.5, 0.5)."""
    node = np.unique([s.meta["scan"] for s in scan], axis=0, return_inverse=True)[1].ravel()
    commanded = np.array([s.meta["spot_offset_px"] for s in scan], float)
    return node, (commanded + 0.5) % 1.0 - 0.5


def _scan_evidence(
    prior: str, choice: dict[str, Any], scurves_px: dict[str, np.ndarray]
) -> tuple[str, dict[str, Any]]:
    """The scan's own evidence on the default (key ``default_choice.scan_evidence``): another
    algorithm replaces ``prior`` (the choice by the reference fit) when its commanded-scored
    S-curve (``[n, 2]`` px per scan position, or per phase node; centred on its mean per axis,
    like the reported RMS) is significantly smaller: the mean over positions of
    ``e_prior^2 - e_other^2``, summed over x and y, above
    `EVIDENCE_SIGMA` standard errors. The comparison is paired on the same frames, so a move's
    stage error, common to both, enters only through the cross term. Of several, the one with
    the smallest S-curve."""
    centred = {n: _centred(e) for n, e in scurves_px.items()}
    base = centred[prior]
    mean_square = {n: float(np.nanmean(np.sum(e**2, axis=1))) for n, e in centred.items()}
    sigmas: dict[str, float] = {}
    for name, errors in centred.items():
        if name == prior:
            continue
        gain = base**2 - errors**2
        gain = gain[np.all(np.isfinite(gain), axis=1)]
        if len(gain) < 3:
            continue
        standard_error = float(np.sqrt(np.sum(gain.var(axis=0, ddof=1)) / len(gain)))
        total = float(gain.mean(axis=0).sum())
        sigmas[name] = total / standard_error if standard_error > 0 else 0.0
    better = [n for n, z in sigmas.items() if z > EVIDENCE_SIGMA]
    evidence = {
        "prior": prior,
        "mean_square_px2": mean_square,
        "gain_over_prior_sigma": sigmas,
        "threshold_sigma": EVIDENCE_SIGMA,
    }
    if not better:
        return prior, {**choice, "scan_evidence": evidence}
    name = min(better, key=lambda n: mean_square[n])
    reason = (
        f"the scan's own S-curve: {name} reads {np.sqrt(mean_square[name]):.4f} px RMS (x and y) "
        f"against {prior}'s {np.sqrt(mean_square[prior]):.4f} px, {sigmas[name]:.1f} standard "
        f"errors better; by the reference fit alone it was {prior} ({choice.get('reason')})"
    )
    chosen = {**choice, "reason": reason, "fallback": False, "scan_evidence": evidence}
    if "warning" in choice:
        scores = choice["scores"]
        chosen["warning"] = (
            f"the pupil model cannot represent these data: chi2/dof "
            f"{scores['epsf_model_chi2_dof']:.3g} at its largest order ({scores['dof']} dof); "
            f"the scan's own S-curve favours {name} by {sigmas[name]:.1f} standard errors, so "
            f"{name} is the default, but epsf_model's figures are outside what its model represents"
        )
    return name, chosen


def _centred(errors_px) -> np.ndarray:
    """Errors ``[n, 2]`` px about their mean per axis (finite rows), as `error_stats` reads
    them: the fitted offset is unknown, so only the deviations are the S-curve."""
    e = np.asarray(errors_px, float)
    return e - np.nanmean(e[np.all(np.isfinite(e), axis=1)], axis=0)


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
