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

from typing import Any, ClassVar

from procedures.base import Group, Param, Procedure
from procedures.bench_protocol import Bench
from procedures.centroiding import algorithm_problems
from procedures.noise_rule import gain_param, read_noise_param
from procedures.reference_psf import ReferenceGrid, ReferencePsf
from station.analysis.centroiders import ALGORITHMS
from station.analysis.coverage import Quantity
from station.runfile import Run

from . import report
from .analysis import analyze_scurve, phase_nodes
from .choice import DEFAULT_ALGORITHM, EVIDENCE_SIGMA, FALLBACK_ALGORITHM
from .plan import PHASE_ORDER_SEED, phase_visits, scan_offsets, scurve_plan
from .results import AlgorithmFigures, ScurveResults, TruthFigures

ALL_ALGORITHMS = tuple(ALGORITHMS)

__all__ = [
    "ALL_ALGORITHMS",
    "DEFAULT_ALGORITHM",
    "EVIDENCE_SIGMA",
    "FALLBACK_ALGORITHM",
    "PHASE_ORDER_SEED",
    "Scurve",
    "phase_nodes",
    "phase_visits",
    "scan_offsets",
    "scored_quantities",
    "trial_checks",
]


def _axes(figures) -> tuple[tuple[str, Any, Any], ...]:
    """``(axis, systematic RMS px, random error px)`` of a row, x then y."""
    return (
        ("x", figures.rms_x_px, figures.random_x_px),
        ("y", figures.rms_y_px, figures.random_y_px),
    )


def _debiased(truth: TruthFigures) -> tuple[Any, Any]:
    """The truth-scored RMS (x, y) px with the nodes' own variance removed (a phase scan), else
    the truth-scored RMS (a grid scan has no node variance)."""
    if truth.phase is None:
        return truth.rms_x_px, truth.rms_y_px
    return truth.phase.rms_debiased_x_px, truth.phase.rms_debiased_y_px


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
    res = ScurveResults.from_json(section)
    truth_rows = res.truth or {}
    out: list[Quantity] = []
    for name, fig in res.algorithms.items():
        truth, budgets = truth_rows[name], res.budgets(name)
        for (axis, rms, _), (_, true_rms, _) in zip(_axes(fig), _axes(truth)):
            budget = budgets[f"systematic_rms_{axis}_px"]
            u_c = budget["combined_standard_uncertainty"]
            out.append(Quantity(f"{name}_systematic_rms_{axis}", "px", rms - true_rms, u_c, rms))
        for axis, true_rms in zip("xy", _debiased(truth)):
            budget = budgets.get(f"systematic_rms_corrected_{axis}_px")
            if budget is None:  # a run analysed before the corrected RMS had a budget
                continue
            out.append(
                Quantity(
                    f"{name}_systematic_rms_corrected_{axis}",
                    "px",
                    budget["value"] - true_rms,
                    budget["combined_standard_uncertainty"],
                    budget["value"],
                )
            )
        for axis, _, random in _axes(fig):
            budget = budgets.get(f"random_{axis}_px")
            if budget is None:  # no random error (a single frame per position)
                continue
            u_c = budget["combined_standard_uncertainty"]
            out.append(Quantity(f"{name}_random_{axis}", "px", None, u_c, random, "study mean"))
    return out


def _numbers(row: AlgorithmFigures | TruthFigures) -> dict[str, Any]:
    """A row's numbers and tables (what a budget reads), without the missing ones."""
    return {k: v for k, v in row.to_json().items() if isinstance(v, (int, float, dict))}


def trial_checks(section: dict[str, Any]) -> dict[str, Any]:
    """The run's own consistency checks, per algorithm: ``<name>.stage_consistent`` of the phase
    scan's scatter check (does the visits' scatter agree with the stated stage + noise; None on
    a grid scan or without a stated stage accuracy), which algorithm was the default, and the
    inputs of the S-curve budgets (``budget_inputs``: each algorithm's figures and the scan
    size), so a budget can be evaluated again on the same trials."""
    res = ScurveResults.from_json(section)
    checks: dict[str, Any] = {"default_algorithm": res.default_algorithm}
    for name, fig in res.algorithms.items():
        checks[f"{name}.stage_consistent"] = fig.stage_consistent
    checks["budget_inputs"] = {
        "positions": res.positions,
        "frames_per_position": res.frames_per_position,
        "algorithms": {name: _numbers(fig) for name, fig in res.algorithms.items()},
        "truth": {name: _numbers(row) for name, row in (res.truth or {}).items()},
    }
    return checks


class Scurve(Procedure):
    """Centroid S-curves for several algorithms (Cao et al. 2019, section 4)."""

    name = "scurve"
    title = "Centroid S-curves"
    roles = {**ReferencePsf.roles, "scan": ("spot_offset_px",)}
    report_arrays = ("scurve",)
    mounts: ClassVar[tuple[str, ...]] = ("detector", "sensor")
    report_section = staticmethod(report.scurve_section)
    summary_figures = staticmethod(report.scurve_figures)
    study_scored = staticmethod(scored_quantities)
    study_checks = staticmethod(trial_checks)
    acceptance_limits = {"scurve_rms_max_px": report.SCURVE_RMS_LIMIT}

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
    read_noise_adu = read_noise_param()
    gain_e_per_adu = gain_param("scan")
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

    def plan(self, bench: Bench):
        yield from scurve_plan(self, bench)

    def analyze(self, run: Run) -> dict[str, Any]:
        return analyze_scurve(self, run)

    def live_summary(self, record) -> str:
        mean = record.mean_frame()
        return f"{record.label}: peak {mean.max():.0f} ADU"
