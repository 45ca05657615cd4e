"""Report content of one run: tables, figures and 3-D surfaces per results section.

Every function tolerates a missing key, a wrong type or an empty array: it shows a dash or a
note instead. Paper figures quoted next to the station's: Cao et al. 2019 (S-curve RMS) and
He et al. 2011 (focal length and principal point), see the project's SEEDS.md.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from station.report import plots
from station.report.html import DASH, Image, Note, Section, Table, fmt
from station.report.numbers import compact, plain, value_with_u
from station.report.render3d import Surface
from station.report.rundata import ReportedProcedure, RunData, error_text, error_traceback
from station.report.signoff import ARCSEC_PER_RAD, as_float

# He et al. eq. 8 in mm about the principal point (station/analysis/distortion_models.py)
ResultsT = TypeVar("ResultsT")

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


def add_appendix(content: RunContent, title: str, anchor: str, blocks: list) -> None:
    """A collapsed diagnostic appendix (nothing when `blocks` is empty)."""
    if blocks:
        content.appendices.append(Section(title, list(blocks), anchor))


def _budgets(raw: dict[str, Any], algorithm: str | None = None) -> dict[str, Any]:
    unc = as_dict(raw.get("uncertainty"))
    if algorithm is not None:
        return as_dict(as_dict(unc.get("algorithms")).get(algorithm))
    return as_dict(unc.get("budgets"))


def value_with_budget_u(budgets: dict[str, Any], key: str, value: Any, unit: str) -> str:
    """`value` ± the U of budget `key` (GUM 7.2.6 rounding), or the value alone."""
    budget = as_dict(budgets.get(key))
    return value_with_u(value, budget.get("expanded_uncertainty"), unit)


def safe_stem(text: str) -> str:
    """`text` reduced to a file stem of letters, digits, ``-`` and ``_`` (never a path)."""
    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")[:60]
    return stem or "x"


def as_dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def float_array(arrays: dict[str, np.ndarray], key: str, ndim: int, cols: int | None = None):
    """A finite float array of `ndim` dims (and `cols` columns), else None."""
    value = arrays.get(key)
    if value is None or value.dtype.kind not in "iuf":
        return None
    value = np.asarray(value, dtype=float)
    if value.ndim != ndim or value.size == 0 or (cols is not None and value.shape[-1] != cols):
        return None
    return value


def add_error_section(content: RunContent, title: str, anchor: str, section: Any) -> bool:
    """Append to `content` the section that says why the results `section` cannot be shown (not
    a JSON object, or the analysis failed); True if it did (the caller shows nothing else)."""
    if not isinstance(section, dict):
        notes = [Note("results section is not a JSON object", "error")]
    elif "error" in section:
        error = section["error"]
        notes = [Note(f"analysis failed: {error_text(error)}", "error", error_traceback(error))]
    else:
        return False
    content.sections.append(Section(title, notes, anchor))
    return True


def read_results(
    run: RunData,
    key: str,
    content: RunContent,
    title: str,
    anchor: str,
    parse: Callable[[dict[str, Any]], ResultsT],
) -> ResultsT | None:
    """The results section `key` of `run` read by `parse` (a procedure's ``from_json``); None
    after appending to `content` the section that says why it cannot be shown."""
    raw = run.results[key]
    if add_error_section(content, title, anchor, raw):
        return None
    return parse(raw)


def add_figure(content: RunContent, section: Section, name: str, fig, caption: str) -> None:
    png = plots.to_png(fig)
    content.figures[name] = png
    section.blocks.append(Image(png, caption, f"{name}.png"))


def short_value(value: Any) -> Any:
    """Long lists are summarised (their elements are tabulated elsewhere)."""
    if isinstance(value, list) and len(value) > 3:
        return f"{len(value)} values"
    return value


def as_pair(value: Any) -> tuple[float, float] | None:
    if isinstance(value, list) and len(value) == 2:
        x, y = as_float(value[0]), as_float(value[1])
        if x is not None and y is not None:
            return x, y
    return None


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
        noise = as_dict(as_dict(section).get("noise_model"))
        estimate = as_float(noise.get(name))
        if estimate is not None:
            source = str(as_dict(noise.get("source")).get(source_key) or default_source)
            source = source if source.startswith("the ") else f"the {source}"
            return f"estimated from {source}: {plain(estimate, unit_of(name), 3)}"
    return "estimated from the data (the estimate is not recorded in results.json)"


def _parameter_value(run: RunData, name: str, entry: Any) -> str:
    value = as_dict(entry).get("value", entry)
    estimated = _estimated(run, name, value)
    if estimated:
        return estimated
    if value == "":
        return "none (empty)"
    return fmt(value)


def parameters_appendix(run: RunData) -> Section | None:
    """The procedure's parameters, those left to the data with the value they were given."""
    params = as_dict(run.meta.get("params"))
    if not params:
        return None
    rows = [
        [name, _parameter_value(run, name, p), as_dict(p).get("unit") or DASH]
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
                if "error" in as_dict(run.results[name])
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
    for key, value in as_dict(section).items():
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
