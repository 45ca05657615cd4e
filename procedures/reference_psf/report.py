"""The reference-psf report section: the reference ePSF, how its grid offsets were registered,
its figure and 3-D surface; and its row of the certificate summary."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import numpy as np

from station.report import plots, sections
from station.report.html import DASH, Note, Section, Table
from station.report.numbers import plain
from station.report.render3d import Surface
from station.report.rundata import RunData
from station.report.sections import RunContent
from station.report.signoff import as_float

from .results import SECTION, ReferencePsfResults

MAX_TABLE_ROWS = 64


def _offsets_table(res: ReferencePsfResults, with_truth: bool) -> Table | None:
    offsets = res.estimated_offsets_px
    if not isinstance(offsets, list) or not offsets:
        return None
    flux = res.flux_relative
    flux = flux if isinstance(flux, list) else []
    commanded = res.commanded_offsets_px
    commanded = commanded if isinstance(commanded, list) else []
    true = res.truth.true_offsets_px if with_truth and res.truth else None
    true = true if isinstance(true, list) and len(true) == len(offsets) else []
    headers = ["image", "commanded (dx, dy) [px]", "estimated (dx, dy) [px]", "relative flux"]
    sigma = res.offset_registration.get("offset_uncertainty_px")
    sigma = sigma if isinstance(sigma, list) and len(sigma) == len(offsets) else []
    if sigma:
        headers.append("uncertainty (x, y) [px, 1 sigma]")
    if true:
        headers += ["true (dx, dy) [px]", "estimated - true [px]"]
    rows = []
    for i, offset in enumerate(offsets[:MAX_TABLE_ROWS]):
        row = [i, commanded[i] if i < len(commanded) else None, offset]
        row.append(flux[i] if i < len(flux) else None)
        if sigma:
            row.append(sigma[i])
        if true:
            est, tru = sections.as_pair(offset), sections.as_pair(true[i])
            diff = [est[0] - tru[0], est[1] - tru[1]] if est and tru else None
            row += [true[i], diff]
        rows.append(row)
    caption = "sub-pixel offsets of the grid images"
    if len(offsets) > MAX_TABLE_ROWS:
        caption += f" (first {MAX_TABLE_ROWS} of {len(offsets)})"
    return Table(headers, rows, caption)


def _registration_blocks(res: ReferencePsfResults) -> list:
    """How the grid offsets were registered, why, and the pupil model's fit against the noise;
    a warning when the data lie outside what the pupil model represents."""
    reg = res.offset_registration
    if not reg:
        return []
    chi2, limit = (
        as_float(reg.get("pupil_model_chi2_per_dof")),
        as_float(reg.get("chi2_per_dof_limit")),
    )
    prior = as_float(reg.get("stage_prior_px"))
    rows = [
        ["offset method", reg.get("method")],
        ["why", reg.get("reason")],
        ["noise of the grid frames", reg.get("noise_source")],
        [
            "pupil model fit chi2 / dof (limit)",
            None if chi2 is None or limit is None else f"{chi2:.3g} ({limit:.3g})",
        ],
        ["pupil model RMS residual [ADU]", as_float(reg.get("pupil_model_rms_residual_adu"))],
        ["noise RMS of the grid samples [ADU]", as_float(reg.get("noise_rms_adu"))],
        [
            "stage prior [px, 1 sigma]",
            None if prior is None else f"{prior:.3g} ({reg.get('stage_prior_source')})",
        ],
        [
            "model-free truncation estimate [px RMS]",
            as_float(reg.get("model_free_truncation_rms_px")),
        ],
    ]
    blocks: list = [Table(["quantity", "value"], rows, "grid offset registration")]
    if chi2 is not None and limit is not None and chi2 > limit:
        blocks.append(
            Note(
                f"the pupil model does not represent these data: its fit residual is "
                f"{math.sqrt(chi2):.2g} x the noise (chi2/dof {chi2:.3g} > {limit:.3g}); "
                + (
                    "the grid offsets were registered with it all the same "
                    "(registration = pupil; -p registration=auto registers them model-free)"
                    if reg.get("method") == "pupil-model"
                    else "the grid offsets were registered without it"
                )
                + ", and epsf_model results rest on a model outside the optics",
                "warn",
            )
        )
    elif chi2 is None:
        blocks.append(
            Note(
                "no noise model for the grid frames (none stated, none measurable): the pupil "
                "model's fit could not be judged"
                + (
                    "; offsets registered with it (registration = pupil)"
                    if reg.get("method") == "pupil-model"
                    else "; offsets registered without it"
                ),
                "warn",
            )
        )
    return blocks


def reference_psf_section(run: RunData, prefix: str, content: RunContent) -> None:
    title, anchor = f"Reference ePSF — {run.title}", f"{prefix}epsf"
    parse = ReferencePsfResults.from_json
    res = sections.read_results(run, SECTION, content, title, anchor, parse)
    if res is None:
        return
    section = Section(title, [], anchor)
    centroid = sections.as_pair(res.centroid_px)
    rows = [
        ["oversampling M", plain(res.oversampling)],
        ["window", plain(res.window_px, "px")],
        [
            "reference centroid (x, y) in its window",
            DASH if centroid is None else f"({plain(centroid[0])}, {plain(centroid[1])}) px",
        ],
        ["energy above the grid Nyquist", plain(res.energy_above_nyquist, "", 3)],
        ["M sufficient", plain(res.m_sufficient)],
        ["recommended M", plain(res.recommended_m)],
    ]
    section.blocks.append(Table(["quantity", "value"], rows, "reference ePSF"))
    diagnostics = list(_registration_blocks(res))
    offsets_table = _offsets_table(res, with_truth=False)
    if offsets_table:
        diagnostics.append(offsets_table)
    truth = res.truth
    true_offsets = _offsets_table(res, with_truth=True) if truth and truth.true_offsets_px else None
    if true_offsets:
        true_offsets.caption = f"grid offsets ({run.title}) against the simulator's true offsets"
        content.truth.append(true_offsets)
    grid_title = f"Grid offsets and their registration — {run.title}"
    sections.add_appendix(content, grid_title, f"{prefix}epsf-grid", diagnostics)
    if truth:
        names = {f.name for f in fields(truth)}
        rows = [  # in the stored (sorted) order of the section's truth
            [
                name,
                sections.short_value(getattr(res, name, None)),
                sections.short_value(getattr(truth, name)),
            ]
            for name in sorted(stored_truth_keys(run.results[SECTION]) & names)
        ]
        caption = f"reference ePSF ({run.title}): estimate vs the simulator's truth"
        content.truth.append(Table(["quantity", "estimate", "simulator truth"], rows, caption))
    arrays = run.arrays.get("reference_epsf", {})
    samples = sections.float_array(arrays, "samples", 2)
    stored_m = arrays.get("oversampling")
    m = as_float(stored_m.item()) if stored_m is not None and stored_m.size == 1 else None
    m = m or as_float(res.oversampling)
    if samples is None or m is None or m < 1 or not np.isfinite(samples).all():
        section.blocks.append(Note("no usable ePSF samples (results/reference_epsf.npz)", "warn"))
    else:
        m_int = int(round(m))
        fig = plots.epsf_figure(samples, m_int)
        caption = "reference ePSF: image, radial profile, spectrum (computed from the samples)"
        sections.add_figure(content, section, f"{prefix}epsf", fig, caption)
        rows_px = np.arange(samples.shape[0]) / m_int
        cols_px = np.arange(samples.shape[1]) / m_int
        x, y = np.meshgrid(cols_px, rows_px)
        peak = float(samples.max()) or 1.0
        content.surfaces[f"{prefix}epsf_3d"] = Surface(
            x, y, samples / peak, "reference ePSF surface (x, y in px)", "relative intensity"
        )
        content.render_slots[f"{prefix}epsf_3d"] = section
    content.sections.append(section)


def stored_truth_keys(raw: dict[str, Any]) -> set[str]:
    """The keys of a stored section's ``truth`` (a run written before one of them holds fewer)."""
    return set(sections.as_dict(raw.get("truth")))


def reference_figures(raw: dict[str, Any], notes: list[str]) -> list[list[Any]]:
    """The certificate summary's row of the section: M, the window, and whether M sufficed."""
    res = ReferencePsfResults.from_json(raw)
    rows = [
        [
            "reference ePSF",
            f"M = {plain(res.oversampling)}, {plain(res.window_px)} px window",
            "sufficient" if res.m_sufficient else
            "M below what the spectrum asks for "
            f"(recommended M = {plain(res.recommended_m)})",
        ]
    ]  # fmt: skip
    return rows
