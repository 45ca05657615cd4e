"""The scurve report section: per-algorithm S-curve errors beside Cao et al. 2019, the default
algorithm and why, the pupil model's fit and the Cramer-Rao bound, the uncertainty budgets and
the figures; its rows of the certificate summary and its acceptance check."""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from station.report import plots, sections, summary
from station.report.budget import budget_blocks
from station.report.html import Image, Note, Section, Table
from station.report.numbers import finite, plain, value_with_u
from station.report.rundata import RunData
from station.report.sections import RunContent
from station.report.signoff import Extracted, LimitSpec, as_float

from .results import CAO_LAB_PX, CAO_SIMULATION_PX, SECTION, AlgorithmFigures, ScurveResults


def _paper_key(name: str) -> str:
    key = re.sub(r"[^a-z]", "", name.lower())
    if "sine" in key or "sin" == key:
        return "cog+sine"
    if key.startswith("resampl") or key == "epsf":
        return "resampling"
    return key


def _rms_table(res: ScurveResults) -> Table:
    """Per algorithm: systematic RMS and random error ± U (k = 2), peak-to-valley, and Cao et al.
    2019 beside (the truth-scored figures are in the simulated-bench appendix)."""
    headers = ["algorithm", "systematic RMS x", "systematic RMS y", "random x", "random y"]
    headers += ["PV x [px]", "PV y [px]"]
    with_bad = any(v.bad_windows is not None for v in res.algorithms.values())
    if with_bad:
        headers.append("rejected windows")
    headers += ["Cao 2019 simulation [px]", "Cao 2019 lab [px]"]
    if res.paper:
        headers.append("paper value given by the run [px]")
    rows = []
    for name, fig in res.algorithms.items():
        budgets = res.budgets(name)
        label = f"{name} (default)" if name == res.default_algorithm else name
        row = [label]
        for value, budget_key in (
            (fig.rms_x_px, "systematic_rms_x_px"),
            (fig.rms_y_px, "systematic_rms_y_px"),
            (fig.random_x_px, "random_x_px"),
            (fig.random_y_px, "random_y_px"),
        ):
            row.append(sections.value_with_budget_u(budgets, budget_key, value, "px"))
        row += [plain(fig.pv_x_px, "", 3), plain(fig.pv_y_px, "", 3)]
        if with_bad:
            row.append(fig.bad_windows)
        key = _paper_key(name)
        row += [CAO_SIMULATION_PX.get(key), CAO_LAB_PX.get(key)]
        if res.paper:
            row.append(as_float(res.paper.get(name, res.paper.get(key))))
        rows.append(row)
    caption = (
        "S-curve errors per algorithm, value ± U (k = 2), beside Cao et al. 2019 (systematic "
        "RMS; simulation at defocus 0.6 lambda, lab with 3.75 um pixels); random: one frame"
    )
    return Table(headers, rows, caption)


def _constrained_fit_notes(res: ScurveResults) -> list[Note]:
    """One line per algorithm that fixed a term some frames could not identify (gauss: a width
    that collapsed on an undersampled spot at a pixel edge)."""
    frames = res.positions * res.frames_per_position if res.positions else None
    notes = []
    for name, fig in res.algorithms.items():
        if fig.constrained_fits:
            of = f" of {frames}" if frames else ""
            notes.append(
                Note(
                    f"{name}: {fig.constrained_fits}{of} frames fitted a width far below the "
                    "batch's (an undersampled spot at a pixel edge, where the width is not "
                    "identified) and were fitted again with the batch-median width; their "
                    "centroids are the refitted ones."
                )
            )
    return notes


def _scurve_truth_table(res: ScurveResults) -> Table | None:
    """Every truth-scored figure beside the commanded-scored one of the same name."""
    rows = []
    for name, true_row in (res.truth or {}).items():
        measured = res.algorithms.get(name, AlgorithmFigures()).to_json()
        for key, true_value in sorted(true_row.to_json().items()):
            if true_value is None:  # not stored (a run made before that figure)
                continue
            est, tru = as_float(measured.get(key)), as_float(true_value)
            diff = est - tru if est is not None and tru is not None else None
            rows.append([name, key, est, tru, diff])
    if not rows:
        return None
    headers = ["algorithm", "quantity", "measured", "simulator truth", "measured - truth"]
    return Table(headers, rows, "S-curve figures vs the simulator's truth")


def scurve_section(run: RunData, prefix: str, content: RunContent) -> None:
    title, anchor = f"Centroid S-curves — {run.title}", f"{prefix}scurve"
    res = sections.read_results(run, SECTION, content, title, anchor, ScurveResults.from_json)
    if res is None:
        return
    choice = default_choice_blocks(res)
    notes = [*_constrained_fit_notes(res), *(b for b in choice if isinstance(b, Note))]
    section = Section(title, [_rms_table(res), *notes], anchor)
    fit_blocks = [b for b in choice if not isinstance(b, Note)]
    fit_title = f"S-curve: the pupil model's fit and the Cramer-Rao bound — {run.title}"
    sections.add_appendix(
        content, fit_title, f"{prefix}scurve-fit", [*fit_blocks, *cramer_rao_blocks(res)]
    )
    algorithm = res.default_algorithm
    sections.add_appendix(
        content,
        f"S-curve: uncertainty budgets line by line ({algorithm}) — {run.title}",
        f"{prefix}scurve-budgets",
        budget_blocks(res.uncertainty, algorithm=algorithm),
    )
    truth_table = _scurve_truth_table(res)
    if truth_table:
        truth_table.caption = f"S-curve figures ({run.title}) vs the simulator's truth"
        content.truth.append(truth_table)
    arrays = run.arrays.get("scurve", {})
    offsets = sections.float_array(arrays, "true_offset_px", 2, 2)
    errors = _per_algorithm(arrays, "err_", offsets)
    if offsets is None or not errors:
        section.blocks.append(Note("no usable S-curve arrays (results/scurve.npz)", "warn"))
    else:
        fig = plots.scurve_figure(offsets, errors, "S-curves: centroid error vs the spot offset")
        caption = "centroid error vs spot offset (mean over the repeated positions)"
        sections.add_figure(content, section, f"{prefix}scurve", fig, caption)
    resid = sections.float_array(arrays, "reference_residual_sigma", 2)
    if resid is not None and resid.size and content.appendices:
        m = as_float(sections.as_dict(res.epsf_model_fit).get("oversampling")) or 1
        fig = plots.fit_residual_figure(resid, int(m), "epsf_model: reference fit residual")
        caption = "reference ePSF minus the chosen pupil model, in noise sigma per sample"
        fit_appendix = next(
            (a for a in content.appendices if a.anchor == f"{prefix}scurve-fit"), None
        )
        sections.add_figure(
            content, fit_appendix or section, f"{prefix}scurve_model_residual", fig, caption
        )
    truth_errors = _per_algorithm(arrays, "truth_err_", offsets)
    if offsets is not None and truth_errors:
        title = "S-curves against the simulator's true spot position"
        fig = plots.scurve_figure(offsets, truth_errors, title)
        png = plots.to_png(fig)
        content.figures[f"{prefix}scurve_truth"] = png
        caption = f"simulator truth ({run.title}): centroid error against the true spot position"
        content.truth.append(Image(png, caption, f"{prefix}scurve_truth.png"))
    content.sections.append(section)


def cramer_rao_blocks(res: ScurveResults) -> list:
    """Random error over the Cramer-Rao bound of one frame, per algorithm and axis (key
    ``cramer_rao`` and ``algorithms.<name>.crb_ratio_*``); nothing for runs made before it."""
    bound = res.cramer_rao
    if not bound:
        return []
    if "error" in bound:
        return [Note(f"Cramer-Rao bound not computed: {bound['error']}", "warn")]
    rows = [
        [name, as_float(fig.crb_ratio_x), as_float(fig.crb_ratio_y)]
        for name, fig in res.algorithms.items()
    ]
    sx, sy = (
        "n/a" if v is None else f"{v:.3g}"
        for v in (as_float(bound.get("sigma_x_px")), as_float(bound.get("sigma_y_px")))
    )
    caption = (
        f"random error / Cramer-Rao bound of one frame (bound {sx} / {sy} px x / y, "
        f"from the {bound.get('from')}; 1 = efficient; empty where the frames are noise-free)"
    )
    return [Table(["algorithm", "random / CRB x", "random / CRB y"], rows, caption)]


def default_choice_blocks(res: ScurveResults) -> list:
    """Which algorithm is the default and why; the pupil model's fit against the noise; a
    warning when the model cannot represent the data."""
    choice = res.default_choice
    blocks: list = [
        Note(
            f"default algorithm: {res.default_algorithm} — "
            f"{choice.get('reason', 'no reason recorded')}"
        )
    ]
    if choice.get("warning"):
        blocks.append(Note(str(choice.get("warning")), "warn"))
    fit = sections.as_dict(res.epsf_model_fit)
    if fit:
        steps = [s.get("added") for s in fit.get("steps", []) if isinstance(s, dict)]
        rows = [
            ["chi2 / dof", fit.get("chi2_dof")],
            ["degrees of freedom", fit.get("dof")],
            ["residual reaches the noise", fit.get("reached_noise")],
            ["noise model", fit.get("noise")],
            ["noise present in the grid frames (of the model's)", fit.get("noise_present")],
            ["RMS residual / peak", fit.get("rms_residual_rel_peak")],
            ["Noll terms", ", ".join(str(j) for j in fit.get("noll") or []) or None],
            ["pixel-response terms", fit.get("pixel_response") or "none"],
            ["terms added to the base", ", ".join(str(s) for s in steps if s) or "none"],
            ["grid registered with", fit.get("registered_with")],
        ]
        blocks.append(Table(["quantity", "value"], rows, "epsf_model: reference fit"))
    return blocks


def _per_algorithm(
    arrays: dict[str, np.ndarray], key_prefix: str, offsets: np.ndarray | None
) -> dict[str, np.ndarray]:
    """``{algorithm: [n, 2] error}`` from the arrays named ``<key_prefix><algorithm>``."""
    if offsets is None:
        return {}
    found = {}
    for key in sorted(arrays):
        if key.startswith(key_prefix):
            error = sections.float_array(arrays, key, 2, 2)
            if error is not None and len(error) == len(offsets):
                found[key[len(key_prefix) :]] = error
    return found


def scurve_figures(raw: dict[str, Any], notes: list[str]) -> list[list[Any]]:
    """Rows of the S-curve section: the default algorithm's systematic and random error."""
    res = ScurveResults.from_json(raw)
    algorithm = res.default_algorithm
    if not isinstance(algorithm, str):
        return [["S-curve", "no default algorithm recorded", ""]]
    budgets = res.budgets(algorithm)
    fig = res.default or AlgorithmFigures()
    rows = [
        [
            "S-curve: default centroid algorithm",
            algorithm,
            res.default_choice.get("reason") or "",
        ]
    ]
    for axis, fallback in (("x", fig.rms_x_px), ("y", fig.rms_y_px)):
        rows.append(_systematic_row(budgets, axis, fallback, algorithm, notes))
    for key, fallback, label in (
        ("random_x_px", fig.random_x_px, "random error x (1 frame)"),
        ("random_y_px", fig.random_y_px, "random error y (1 frame)"),
    ):
        row = summary.budget_figure(budgets, key, f"{label} ({algorithm})", notes)
        if row is None:
            row = [f"{label} ({algorithm})", plain(finite(fallback), "px", 3), "no budget recorded"]
        rows.append(row)
    return rows


def _systematic_row(
    budgets: dict[str, Any], axis: str, fallback: Any, algorithm: str, notes: list[str]
) -> list[Any]:
    """The certificate's systematic RMS on `axis`: the RMS with the nodes' stated noise removed
    (``systematic_rms_corrected_*``, the figure whose U the S-curve study validated,
    docs/study.md), the reported RMS beside it; the reported RMS alone where a run has no
    corrected budget."""
    label = f"S-curve systematic RMS {axis} ({algorithm})"
    reported = budgets.get(f"systematic_rms_{axis}_px")
    if isinstance(reported, dict):
        text = value_with_u(reported.get("value"), reported.get("expanded_uncertainty"), "px")
        note = f"node noise removed; as measured {text}"
        row = summary.budget_figure(
            budgets, f"systematic_rms_corrected_{axis}_px", label, notes, note
        )
        if row is not None:
            return row
        row = summary.budget_figure(budgets, f"systematic_rms_{axis}_px", label, notes)
        if row is not None:
            return row
    return [label, plain(finite(fallback), "px", 3), "no budget recorded"]


def _scurve_rms(section: dict[str, Any]) -> Extracted:
    """The acceptance values of ``scurve_rms_max_px``: the default algorithm's RMS x and y."""
    res = ScurveResults.from_json(section)
    row = res.default
    if row is None:
        note = "no default_algorithm in the S-curve results"
        yield "S-curve RMS x", None, note
        yield "S-curve RMS y", None, note
        return
    yield f"S-curve RMS x ({res.default_algorithm})", as_float(row.rms_x_px), ""
    yield f"S-curve RMS y ({res.default_algorithm})", as_float(row.rms_y_px), ""


SCURVE_RMS_LIMIT = LimitSpec("px", _scurve_rms)
