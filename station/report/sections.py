"""Report content of one run: tables, figures and 3-D surfaces per results section.

Every function tolerates a missing key, a wrong type or an empty array: it shows a dash or a
note instead. Paper figures quoted next to the station's: Cao et al. 2019 (S-curve RMS) and
He et al. 2011 (focal length and principal point), see the project's SEEDS.md.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.report import plots
from station.report.budget import budget_blocks
from station.report.html import DASH, Image, Note, Section, Table, fmt
from station.report.numbers import compact, plain, value_with_u
from station.report.render3d import Surface
from station.report.rundata import ReportedProcedure, RunData, error_text, error_traceback
from station.report.signoff import ARCSEC_PER_RAD, as_float

# Cao et al. 2019, systematic S-curve RMS in px (defocus 0.6 lambda simulation; lab experiment).
CAO_SIMULATION_PX = {"cog": 0.040, "resampling": 0.006}
CAO_LAB_PX = {"cog": 0.148, "cog+sine": 0.024, "resampling": 0.008}
MAX_TABLE_ROWS = 64
# He et al. eq. 8 in mm about the principal point (station/analysis/distortion_models.py)
BROWN_UNITS = {"k1": "mm⁻²", "k2": "mm⁻⁴", "k3": "mm⁻⁶", "p1": "mm⁻¹", "p2": "mm⁻¹", "p3": "mm⁻²"}


@dataclass
class RunContent:
    """What one run adds to a report; figure and surface names are safe file stems."""

    sections: list[Section] = field(default_factory=list)
    figures: dict[str, bytes] = field(default_factory=dict)
    surfaces: dict[str, Surface] = field(default_factory=dict)
    render_slots: dict[str, Section] = field(default_factory=dict)
    appendices: list[Section] = field(default_factory=list)  # diagnostics, collapsed
    truth: list[Table | Image | Note] = field(default_factory=list)  # scored against the sim


def _appendix(content: RunContent, title: str, anchor: str, blocks: list) -> None:
    """A collapsed diagnostic appendix (nothing when `blocks` is empty)."""
    if blocks:
        content.appendices.append(Section(title, list(blocks), anchor))


def _budgets(raw: dict[str, Any], algorithm: str | None = None) -> dict[str, Any]:
    unc = _dict(raw.get("uncertainty"))
    if algorithm is not None:
        return _dict(_dict(unc.get("algorithms")).get(algorithm))
    return _dict(unc.get("budgets"))


def _vu(budgets: dict[str, Any], key: str, value: Any, unit: str) -> str:
    """`value` ± the U of budget `key` (GUM 7.2.6 rounding), or the value alone."""
    budget = _dict(budgets.get(key))
    return value_with_u(value, budget.get("expanded_uncertainty"), unit)


def safe_stem(text: str) -> str:
    """`text` reduced to a file stem of letters, digits, ``-`` and ``_`` (never a path)."""
    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")[:60]
    return stem or "x"


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _array(arrays: dict[str, np.ndarray], key: str, ndim: int, cols: int | None = None):
    """A finite float array of `ndim` dims (and `cols` columns), else None."""
    value = arrays.get(key)
    if value is None or value.dtype.kind not in "iuf":
        return None
    value = np.asarray(value, dtype=float)
    if value.ndim != ndim or value.size == 0 or (cols is not None and value.shape[-1] != cols):
        return None
    return value


def _paper_key(name: str) -> str:
    key = re.sub(r"[^a-z]", "", name.lower())
    if "sine" in key or "sin" == key:
        return "cog+sine"
    if key.startswith("resampl") or key == "epsf":
        return "resampling"
    return key


def _error_section(title: str, anchor: str, section: Any) -> Section | None:
    if not isinstance(section, dict):
        return Section(title, [Note("results section is not a JSON object", "error")], anchor)
    if "error" in section:
        error = section["error"]
        note = Note(f"analysis failed: {error_text(error)}", "error", error_traceback(error))
        return Section(title, [note], anchor)
    return None


def _figure(content: RunContent, section: Section, name: str, fig, caption: str) -> None:
    png = plots.to_png(fig)
    content.figures[name] = png
    section.blocks.append(Image(png, caption, f"{name}.png"))


def _short(value: Any) -> Any:
    """Long lists are summarised (their elements are tabulated elsewhere)."""
    if isinstance(value, list) and len(value) > 3:
        return f"{len(value)} values"
    return value


def _pair(value: Any) -> tuple[float, float] | None:
    if isinstance(value, list) and len(value) == 2:
        x, y = as_float(value[0]), as_float(value[1])
        if x is not None and y is not None:
            return x, y
    return None


def _offsets_table(raw: dict[str, Any], truth: dict[str, Any]) -> Table | None:
    offsets = raw.get("estimated_offsets_px")
    if not isinstance(offsets, list) or not offsets:
        return None
    flux = raw.get("flux_relative")
    flux = flux if isinstance(flux, list) else []
    commanded = raw.get("commanded_offsets_px")
    commanded = commanded if isinstance(commanded, list) else []
    true = truth.get("true_offsets_px")
    true = true if isinstance(true, list) and len(true) == len(offsets) else []
    headers = ["image", "commanded (dx, dy) [px]", "estimated (dx, dy) [px]", "relative flux"]
    sigma = _dict(raw.get("offset_registration")).get("offset_uncertainty_px")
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
            est, tru = _pair(offset), _pair(true[i])
            diff = [est[0] - tru[0], est[1] - tru[1]] if est and tru else None
            row += [true[i], diff]
        rows.append(row)
    caption = "sub-pixel offsets of the grid images"
    if len(offsets) > MAX_TABLE_ROWS:
        caption += f" (first {MAX_TABLE_ROWS} of {len(offsets)})"
    return Table(headers, rows, caption)


def _registration_blocks(raw: dict[str, Any]) -> list:
    """How the grid offsets were registered, why, and the pupil model's fit against the noise;
    a warning when the data lie outside what the pupil model represents."""
    reg = _dict(raw.get("offset_registration"))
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


def reference_psf(run: RunData, prefix: str, content: RunContent) -> None:
    title, anchor = f"Reference ePSF — {run.title}", f"{prefix}epsf"
    raw = run.results["reference-psf"]
    failed = _error_section(title, anchor, raw)
    if failed:
        content.sections.append(failed)
        return
    section = Section(title, [], anchor)
    centroid = _pair(raw.get("centroid_px"))
    rows = [
        ["oversampling M", plain(raw.get("oversampling"))],
        ["window", plain(raw.get("window_px"), "px")],
        [
            "reference centroid (x, y) in its window",
            DASH if centroid is None else f"({plain(centroid[0])}, {plain(centroid[1])}) px",
        ],
        ["energy above the grid Nyquist", plain(raw.get("energy_above_nyquist"), "", 3)],
        ["M sufficient", plain(raw.get("m_sufficient"))],
        ["recommended M", plain(raw.get("recommended_m"))],
    ]
    section.blocks.append(Table(["quantity", "value"], rows, "reference ePSF"))
    truth = _dict(raw.get("truth"))
    diagnostics = list(_registration_blocks(raw))
    offsets_table = _offsets_table(raw, {})
    if offsets_table:
        diagnostics.append(offsets_table)
    true_offsets = _offsets_table(raw, truth) if truth.get("true_offsets_px") else None
    if true_offsets:
        true_offsets.caption = f"grid offsets ({run.title}) against the simulator's true offsets"
        content.truth.append(true_offsets)
    _appendix(content, f"Grid offsets and their registration — {run.title}", f"{prefix}epsf-grid",
              diagnostics)  # fmt: skip
    if truth:
        rows = [[key, _short(raw.get(key)), _short(value)] for key, value in truth.items()]
        caption = f"reference ePSF ({run.title}): estimate vs the simulator's truth"
        content.truth.append(Table(["quantity", "estimate", "simulator truth"], rows, caption))
    arrays = run.arrays.get("reference_epsf", {})
    samples = _array(arrays, "samples", 2)
    stored_m = arrays.get("oversampling")
    m = as_float(stored_m.item()) if stored_m is not None and stored_m.size == 1 else None
    m = m or as_float(raw.get("oversampling"))
    if samples is None or m is None or m < 1 or not np.isfinite(samples).all():
        section.blocks.append(Note("no usable ePSF samples (results/reference_epsf.npz)", "warn"))
    else:
        m_int = int(round(m))
        fig = plots.epsf_figure(samples, m_int)
        caption = "reference ePSF: image, radial profile, spectrum (computed from the samples)"
        _figure(content, section, f"{prefix}epsf", fig, caption)
        rows_px = np.arange(samples.shape[0]) / m_int
        cols_px = np.arange(samples.shape[1]) / m_int
        x, y = np.meshgrid(cols_px, rows_px)
        peak = float(samples.max()) or 1.0
        content.surfaces[f"{prefix}epsf_3d"] = Surface(
            x, y, samples / peak, "reference ePSF surface (x, y in px)", "relative intensity"
        )
        content.render_slots[f"{prefix}epsf_3d"] = section
    content.sections.append(section)


def _rms_table(raw: dict[str, Any]) -> Table:
    """Per algorithm: systematic RMS and random error ± U (k = 2), peak-to-valley, and Cao et al.
    2019 beside (the truth-scored figures are in the simulated-bench appendix)."""
    algorithms = _dict(raw.get("algorithms"))
    paper = _dict(raw.get("paper"))
    default = raw.get("default_algorithm")
    headers = ["algorithm", "systematic RMS x", "systematic RMS y", "random x", "random y"]
    headers += ["PV x [px]", "PV y [px]"]
    with_bad = any("bad_windows" in _dict(v) for v in algorithms.values())
    if with_bad:
        headers.append("rejected windows")
    headers += ["Cao 2019 simulation [px]", "Cao 2019 lab [px]"]
    if paper:
        headers.append("paper value given by the run [px]")
    rows = []
    for name, value in algorithms.items():
        row_data = _dict(value)
        budgets = _budgets(raw, str(name))
        label = f"{name} (default)" if name == default else name
        row = [label]
        for key, budget_key in (
            ("rms_x_px", "systematic_rms_x_px"),
            ("rms_y_px", "systematic_rms_y_px"),
            ("random_x_px", "random_x_px"),
            ("random_y_px", "random_y_px"),
        ):
            row.append(_vu(budgets, budget_key, row_data.get(key), "px"))
        row += [plain(row_data.get("pv_x_px"), "", 3), plain(row_data.get("pv_y_px"), "", 3)]
        if with_bad:
            row.append(row_data.get("bad_windows"))
        key = _paper_key(str(name))
        row += [CAO_SIMULATION_PX.get(key), CAO_LAB_PX.get(key)]
        if paper:
            row.append(as_float(paper.get(name, paper.get(key))))
        rows.append(row)
    caption = (
        "S-curve errors per algorithm, value ± U (k = 2), beside Cao et al. 2019 (systematic "
        "RMS; simulation at defocus 0.6 lambda, lab with 3.75 um pixels); random: one frame"
    )
    return Table(headers, rows, caption)


def _scurve_truth_table(raw: dict[str, Any]) -> Table | None:
    truth = _dict(raw.get("truth"))
    algorithms = _dict(raw.get("algorithms"))
    rows = []
    for name, true_row in truth.items():
        measured = _dict(algorithms.get(name))
        for key, true_value in _dict(true_row).items():
            est, tru = as_float(measured.get(key)), as_float(true_value)
            diff = est - tru if est is not None and tru is not None else None
            rows.append([name, key, est, tru, diff])
    if not rows:
        return None
    headers = ["algorithm", "quantity", "measured", "simulator truth", "measured - truth"]
    return Table(headers, rows, "S-curve figures vs the simulator's truth")


def scurve(run: RunData, prefix: str, content: RunContent) -> None:
    title, anchor = f"Centroid S-curves — {run.title}", f"{prefix}scurve"
    raw = run.results["scurve"]
    failed = _error_section(title, anchor, raw)
    if failed:
        content.sections.append(failed)
        return
    choice = _default_choice_blocks(raw)
    section = Section(title, [_rms_table(raw), *(b for b in choice if isinstance(b, Note))], anchor)
    fit_blocks = [b for b in choice if not isinstance(b, Note)]
    _appendix(content, f"S-curve: the pupil model's fit and the Cramer-Rao bound — {run.title}",
              f"{prefix}scurve-fit", [*fit_blocks, *_cramer_rao_blocks(raw)])  # fmt: skip
    algorithm = raw.get("default_algorithm")
    _appendix(
        content,
        f"S-curve: uncertainty budgets line by line ({algorithm}) — {run.title}",
        f"{prefix}scurve-budgets",
        budget_blocks(raw.get("uncertainty"), algorithm=algorithm),
    )
    truth_table = _scurve_truth_table(raw)
    if truth_table:
        truth_table.caption = f"S-curve figures ({run.title}) vs the simulator's truth"
        content.truth.append(truth_table)
    arrays = run.arrays.get("scurve", {})
    offsets = _array(arrays, "true_offset_px", 2, 2)
    errors = _per_algorithm(arrays, "err_", offsets)
    if offsets is None or not errors:
        section.blocks.append(Note("no usable S-curve arrays (results/scurve.npz)", "warn"))
    else:
        fig = plots.scurve_figure(offsets, errors, "S-curves: centroid error vs the spot offset")
        caption = "centroid error vs spot offset (mean over the repeated positions)"
        _figure(content, section, f"{prefix}scurve", fig, caption)
    resid = _array(arrays, "reference_residual_sigma", 2)
    if resid is not None and resid.size and content.appendices:
        m = as_float(_dict(raw.get("epsf_model_fit")).get("oversampling")) or 1
        fig = plots.fit_residual_figure(resid, int(m), "epsf_model: reference fit residual")
        caption = "reference ePSF minus the chosen pupil model, in noise sigma per sample"
        fit_appendix = next(
            (a for a in content.appendices if a.anchor == f"{prefix}scurve-fit"), None
        )
        _figure(content, fit_appendix or section, f"{prefix}scurve_model_residual", fig, caption)
    truth_errors = _per_algorithm(arrays, "truth_err_", offsets)
    if offsets is not None and truth_errors:
        title = "S-curves against the simulator's true spot position"
        fig = plots.scurve_figure(offsets, truth_errors, title)
        png = plots.to_png(fig)
        content.figures[f"{prefix}scurve_truth"] = png
        caption = f"simulator truth ({run.title}): centroid error against the true spot position"
        content.truth.append(Image(png, caption, f"{prefix}scurve_truth.png"))
    content.sections.append(section)


def _cramer_rao_blocks(raw: dict[str, Any]) -> list:
    """Random error over the Cramer-Rao bound of one frame, per algorithm and axis (key
    ``cramer_rao`` and ``algorithms.<name>.crb_ratio_*``); nothing for runs made before it."""
    bound = _dict(raw.get("cramer_rao"))
    if not bound:
        return []
    if "error" in bound:
        return [Note(f"Cramer-Rao bound not computed: {bound['error']}", "warn")]
    rows = [
        [name, as_float(_dict(v).get("crb_ratio_x")), as_float(_dict(v).get("crb_ratio_y"))]
        for name, v in _dict(raw.get("algorithms")).items()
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


def _default_choice_blocks(raw: dict[str, Any]) -> list:
    """Which algorithm is the default and why; the pupil model's fit against the noise; a
    warning when the model cannot represent the data."""
    choice = _dict(raw.get("default_choice"))
    blocks: list = [
        Note(
            f"default algorithm: {raw.get('default_algorithm')} — "
            f"{choice.get('reason', 'no reason recorded')}"
        )
    ]
    if choice.get("warning"):
        blocks.append(Note(str(choice.get("warning")), "warn"))
    fit = _dict(raw.get("epsf_model_fit"))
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
            error = _array(arrays, key, 2, 2)
            if error is not None and len(error) == len(offsets):
                found[key[len(key_prefix) :]] = error
    return found


# A parameter whose default 0 means "estimated from the data": where the estimate is stored
# (a results section's ``noise_model``) and, when that does not say, where it came from.
ESTIMATED_PARAMETERS = {
    "read_noise_adu": ("read_noise", "the dark"),
    "gain_e_per_adu": ("gain", "the frames (photon transfer)"),
}
UNIT_SUFFIXES = (
    ("_e_per_s_per_px2", "e-/s/px²"), ("_e_per_s", "e-/s"), ("_e_per_adu", "e-/ADU"),
    ("_waves_rms", "waves RMS"), ("_arcsec", "arcsec"), ("_urad", "µrad"), ("_rad", "rad"),
    ("_deg", "deg"), ("_mm", "mm"), ("_um", "µm"), ("_nm", "nm"), ("_px", "px"),
    ("_adu", "ADU"), ("_s", "s"), ("_c", "°C"),
)  # fmt: skip
MAX_TRUTH_VECTOR = 4  # longer truth arrays go to the .npz, never into the page


def unit_of(key: str) -> str:
    """The unit a name carries in its suffix (``focal_mm`` -> ``mm``), else ``""``."""
    return next((unit for suffix, unit in UNIT_SUFFIXES if key.endswith(suffix)), "")


def _estimated(run: RunData, name: str, value: Any) -> str | None:
    """``estimated from the dark: 2.44 ADU`` for a parameter left to the data, else None."""
    if name not in ESTIMATED_PARAMETERS or as_float(value) not in (0.0,):
        return None
    source_key, default_source = ESTIMATED_PARAMETERS[name]
    for section in run.results.values():
        noise = _dict(_dict(section).get("noise_model"))
        estimate = as_float(noise.get(name))
        if estimate is not None:
            source = str(_dict(noise.get("source")).get(source_key) or default_source)
            source = source if source.startswith("the ") else f"the {source}"
            return f"estimated from {source}: {plain(estimate, unit_of(name), 3)}"
    return "estimated from the data (the estimate is not recorded in results.json)"


def _parameter_value(run: RunData, name: str, entry: Any) -> str:
    value = _dict(entry).get("value", entry)
    estimated = _estimated(run, name, value)
    if estimated:
        return estimated
    if value == "":
        return "none (empty)"
    return fmt(value)


def parameters_appendix(run: RunData) -> Section | None:
    """The procedure's parameters, those left to the data with the value they were given."""
    params = _dict(run.meta.get("params"))
    if not params:
        return None
    rows = [
        [name, _parameter_value(run, name, p), _dict(p).get("unit") or DASH]
        for name, p in params.items()
    ]
    table = Table(["parameter", "value", "unit"], rows, f"procedure parameters ({run.procedure})")
    return Section(f"Parameters — {run.title}", [table], "")


def truth_blocks(truth: dict[str, Any], stem: str) -> tuple[list[Table], dict[str, np.ndarray]]:
    """The simulator's truth as tables of named quantities with units; arrays (longer than
    `MAX_TRUTH_VECTOR` numbers, or nested) are returned to be saved as ``<stem>.npz``, and
    the table names their key there."""
    scalars: list[list[Any]] = []
    groups: dict[str, list[list[Any]]] = {}
    arrays: dict[str, np.ndarray] = {}

    def add(rows: list[list[Any]], key: str, label: str, value: Any, unit: str = "") -> None:
        """One row (or a group table of a mapping); `unit`: the parent's, if `label` has none."""
        unit = unit_of(label) or unit
        if key.startswith("distortion.") and label in BROWN_UNITS:
            unit = BROWN_UNITS[label]
        if isinstance(value, dict):
            for sub, sub_value in value.items():
                add(groups.setdefault(label, []), f"{key}.{sub}", str(sub), sub_value, unit)
            if not value:
                rows.append([label, "none", DASH])
            return
        if isinstance(value, list):
            try:
                array = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                array = None
            if not value:
                rows.append([label, "none", DASH])
            elif array is not None and array.ndim == 1 and array.size <= MAX_TRUTH_VECTOR:
                text = "(" + ", ".join(compact(v) for v in array) + ")"
                rows.append([label, text, unit or DASH])
            elif array is not None:
                arrays[key] = array
                shape = " × ".join(str(n) for n in array.shape)
                rows.append([label, f"array {shape}: in {stem}.npz, key {key}", unit or DASH])
            else:
                rows.append([label, f"{len(value)} entries", DASH])
            return
        if value is None:
            rows.append([label, "none", DASH])
        elif isinstance(value, str | bool):
            rows.append([label, fmt(value), DASH])
        else:
            rows.append([label, compact(value), unit or DASH])

    for key, value in truth.items():
        add(scalars, key, key, value)
    headers = ["quantity", "value", "unit"]
    tables = [Table(headers, scalars, "simulated bench: named quantities")] if scalars else []
    tables += [Table(headers, rows, f"simulated bench: {name}") for name, rows in groups.items()]
    return tables, arrays


def run_content(run: RunData, prefix: str, procedures: Sequence[ReportedProcedure]) -> RunContent:
    """Sections, figures and 3-D surfaces of one run (`prefix` keeps names unique).

    Each of `procedures` whose results section the run holds adds it with its own
    `report_section`, in the order given; the other sections are listed as not plotted.
    """
    content = RunContent()
    built = set()
    for procedure in procedures:
        if procedure.name in run.results and procedure.report_section is not None:
            procedure.report_section(run, prefix, content)
            built.add(procedure.name)
    others = [name for name in run.results if name not in built]
    if others:
        rows = [
            [
                name,
                error_text(run.results[name]["error"])
                if "error" in _dict(run.results[name])
                else "present",
            ]
            for name in others
        ]
        note = Table(["section", "content"], rows, "other results sections (not plotted)")
        content.sections.append(Section(f"Other results — {run.title}", [note]))
    params = parameters_appendix(run)
    if params is not None:
        params.anchor = f"{prefix}parameters"
        content.appendices.append(params)
    return content


def _scalars(section: Any) -> dict[str, Any]:
    """Numbers, text, short number lists and the per-name tables of a section (no long lists)."""
    out: dict[str, Any] = {}
    for key, value in _dict(section).items():
        if isinstance(value, bool | str | int | float):
            out[key] = value
        elif isinstance(value, list) and len(value) <= 3:
            out[key] = [v if isinstance(v, int | float) else None for v in value]
        elif isinstance(value, dict) and key in ("algorithms", "models", "estimators", "truth"):
            out[key] = {str(k): _scalars(v) if isinstance(v, dict) else v for k, v in value.items()}
    return out


def key_figures(run: RunData) -> dict[str, Any]:
    """The scalar results of each section (no arrays), for summary.json; each angle in rad
    (a top-level ``*_rad`` number) also in arcsec (``*_arcsec``)."""
    figures = {name: _scalars(section) for name, section in run.results.items()}
    for section in figures.values():
        for key, value in list(section.items()):
            rad = as_float(value) if key.endswith("_rad") else None
            if rad is not None:
                section[key.removesuffix("_rad") + "_arcsec"] = rad * ARCSEC_PER_RAD
    return figures


def finite_or_none(value: Any) -> Any:
    """`value` with non-finite floats replaced by None, recursively (strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_none(v) for v in value]
    return value
