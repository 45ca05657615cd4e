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
from scipy.interpolate import griddata
from scipy.spatial import QhullError

from station.report import plots
from station.report.budget import budget_blocks
from station.report.html import DASH, Image, Note, Section, Table, fmt
from station.report.numbers import compact, plain, value_with_u
from station.report.render3d import Surface
from station.report.rundata import ReportedProcedure, RunData, error_text, error_traceback
from station.report.signoff import ARCSEC_PER_RAD, UM_PER_MM, as_float

# He et al. 2011, simulation section 5: focal length (mm) and principal point (px) per estimator.
HE_ESTIMATORS = {
    "lms_raw": (51.5820, (-30.9, -2.0)),
    "ekf_raw": (51.5813, (-28.0, -2.2)),
    "lms_corrected": (51.5031, None),
    "ekf_corrected": (51.5022, None),
}
DETAILED_BUDGETS = (
    "focal_mm",
    "principal_point_x_px",
    "principal_point_y_px",
    "distortion_map_rms_px",
    "distortion_map_max_px",
)
SURFACE_GRID = 80
# He et al. eq. 8 in mm about the principal point (station/analysis/distortion_models.py)
BROWN_MODELS = ("brown", "partition", "brown+spline")  # the models with eq. 8 coefficients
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


def _direction_map_table(raw: dict[str, Any]) -> Table | None:
    """The identified product first: the pixel -> direction map, its frame and hold-out error."""
    dmap = _dict(raw.get("direction_map"))
    if not dmap:
        return None
    angle = as_float(dmap.get("holdout_angle_rad"))
    region = _dict(dmap.get("validity_region_px"))
    x, y = _pair(region.get("x")), _pair(region.get("y"))
    rows = [
        ["frame", f"{dmap.get('frame')}: {dmap.get('frame_meaning')}"],
        ["hold-out residual RMS", plain(dmap.get("holdout_rms_px"), "px")],
        ["hold-out residual RMS (angle)", plain(angle and angle * ARCSEC_PER_RAD, "arcsec")],
        [
            "validity region",
            DASH if x is None or y is None else
            f"x {x[0]:.0f} – {x[1]:.0f} px, y {y[0]:.0f} – {y[1]:.0f} px",
        ],
        ["grid", dmap.get("grid")],
    ]  # fmt: skip
    return Table(["quantity", "value"], rows, "pixel -> direction map (the identified product)")


def _identifiability_blocks(raw: dict[str, Any]) -> list[Table | Note]:
    """Identifiability of the parameter split in numbers and in plain words."""
    ident = _dict(raw.get("identifiability"))
    if not ident:
        return []
    identified = raw.get("principal_point_identified")
    spread = _dict(raw.get("model_selection_spread"))
    pairs = [
        f"{' / '.join(map(str, _dict(p).get('parameters', [])))}: "
        f"{as_float(_dict(p).get('correlation')) or 0.0:+.6f}"
        for p in ident.get("degenerate_pairs") or []
    ]
    null = _dict(ident.get("near_null_direction"))
    rows = [
        ["principal point identified", identified],
        ["why", raw.get("principal_point_identification")],
        ["largest |correlation| principal point / misalignment",
         ident.get("pp_misalignment_max_abs_correlation")],
        ["degenerate pairs (|rho| > 0.99)", "; ".join(pairs) or "none"],
        ["condition number of the normal matrix (equilibrated)", ident.get("condition_number")],
        ["near-null direction (equilibrated units)",
         ", ".join(f"{k} {as_float(v) or 0.0:+.2f}" for k, v in null.items()) or "-"],
        ["models fitting the hold-out equally well", ", ".join(spread.get("models") or [])],
        ["their largest focal-length difference [mm]", spread.get("focal_mm")],
        ["their largest principal-point difference [px]", spread.get("principal_point_px")],
        ["mounting prior", raw.get("mounting_prior") or "none"],
    ]  # fmt: skip
    blocks: list[Table | Note] = [Table(["quantity", "value"], rows, "identifiability")]
    if identified is False:
        blocks.append(
            Note(
                "The principal point is NOT identified by these data. The star positions fix the "
                "pixel -> direction map (above) but not how it splits into a principal point and "
                "a mounting misalignment: moving the principal point by d px and turning the "
                "mounting by d pitch / f images every star alike, and only the perspective "
                "keystone, which prism, tilt and decentring terms of a lens absorb, tells them "
                "apart. A principal point delivered without its misalignment would carry a "
                "boresight error. To identify it, measure the sensor's mounting attitude on its "
                "alignment cube (theodolite or autocollimator) and rerun the analysis with "
                "-p mounting_prior='u,v,w;sigma_arcsec' or a [mounting] config section.",
                "warn",
            )
        )
    return blocks


def _pair_with_u(values: Any, budgets: dict[str, Any], keys: tuple[str, str]) -> str:
    """``(x ± U, y ± U) px`` from the budgets `keys`."""
    pair = _pair(values)
    if pair is None:
        return DASH
    return "(" + ", ".join(_vu(budgets, k, v, "") for k, v in zip(keys, pair)) + ") px"


def _split_table(raw: dict[str, Any]) -> Table:
    """The parameter split (camera model) with U (k = 2) where a budget gives it."""
    budgets = _budgets(raw)
    pp_keys = ("principal_point_x_px", "principal_point_y_px")
    sigma = _pair(raw.get("principal_point_sigma_px"))
    pp_rows = [
        ["principal point (x, y)", _pair_with_u(raw.get("principal_point_px"), budgets, pp_keys)],
        [
            "principal point 1-sigma (fit)",
            DASH if sigma is None else f"({plain(sigma[0], '', 2)}, {plain(sigma[1], '', 2)}) px",
        ],
    ]  # fmt: skip
    if raw.get("principal_point_identified") is False:
        pp_rows = [
            ["principal point", "not identified (see identifiability)"],
            [
                "gauge-dependent principal point, valid only with the misalignment below",
                _pair_with_u(raw.get("principal_point_px"), budgets, pp_keys),
            ],
        ]
    misalignment = raw.get("misalignment_deg")
    mis = (
        "(" + ", ".join(plain(v, "", 4) for v in misalignment) + ") deg"
        if isinstance(misalignment, list) and all(as_float(v) is not None for v in misalignment)
        else DASH
    )
    rotation = _pair(raw.get("principal_point_rotation_px"))
    rows = [
        ["model", raw.get("model")],
        ["focal length f", _vu(budgets, "focal_mm", raw.get("focal_mm"), "mm")],
        ["focal length 1-sigma (fit)", plain(raw.get("focal_sigma_mm"), "mm", 2)],
        *pp_rows,
        ["misalignment (u, v, w)", mis],
        [
            "principal point from rotation",
            DASH if rotation is None else f"({rotation[0]:.1f}, {rotation[1]:.1f}) px",
        ],
        ["residual RMS", plain(raw.get("residual_rms_px"), "px")],
        ["hold-out residual RMS", plain(raw.get("holdout_rms_px"), "px")],
    ]  # fmt: skip
    coefficients = [
        [f"distortion {name}", _vu(budgets, key, b.get("value"), BROWN_UNITS[name])]
        for name in BROWN_UNITS
        if (b := _dict(budgets.get(key := f"coefficient_{name}")))
    ]  # fmt: skip
    return Table(["quantity", "value"], rows + coefficients, "parameter split (camera model)")


def _models_table(raw: dict[str, Any]) -> Table | None:
    """Every candidate's hold-out ± its standard error, its parameters, the tie marked."""
    models = _dict(raw.get("models"))
    if not models:
        return None
    tie = _dict(raw.get("model_selection"))
    tied = set(tie.get("tied") or [])
    rows = []
    for name, value in models.items():
        data = _dict(value)
        sigma = as_float(data.get("holdout_sigma_px"))
        holdout = as_float(data.get("holdout_rms_px"))
        if holdout is None:
            text = DASH
        elif sigma:
            text = value_with_u(holdout, sigma, "px")
        else:
            text = plain(holdout, "px")
        marks = []
        if name == raw.get("model"):
            marks.append("chosen")
        if name == tie.get("lowest_holdout"):
            marks.append("lowest hold-out")
        if name in tied:
            marks.append("tied")
        rows.append(
            [
                name,
                text,
                plain(data.get("residual_rms_px"), "px"),
                data.get("n_params"),
                ", ".join(marks) or DASH,
                data.get("status"),
            ]
        )
    limit = as_float(tie.get("tie_limit_px"))
    caption = "camera models compared (5-fold hold-out)"
    if limit is not None:
        caption += (
            f"; tie: hold-out within {plain(tie.get('equally_good_sigmas'), '', 2)} standard "
            f"errors of the lowest (≤ {plain(limit, 'px')}); the rule: {tie.get('rule')}"
        )
    headers = ["model", "hold-out RMS ± 1 standard error", "in-sample RMS", "parameters"]
    headers += ["selection", "status"]
    return Table(headers, rows, caption)


def _angular_distance_table(raw: dict[str, Any]) -> Table | None:
    classic = as_float(raw.get("angular_distance_classic_rad"))
    calibrated = as_float(raw.get("angular_distance_calibrated_rad"))
    if classic is None and calibrated is None:
        return None
    held = _dict(raw.get("angular_distance_holdout_rad"))
    h_classic, h_calibrated = as_float(held.get("classic")), as_float(held.get("calibrated"))

    def ratio(a, b):
        return plain(b / a, "", 3) if a and b is not None else DASH

    def arcsec(value):
        return plain(value * ARCSEC_PER_RAD, "", 4) if value is not None else DASH

    rows = [
        ["classic (no distortion correction)", arcsec(classic), arcsec(h_classic)],
        ["calibrated", arcsec(calibrated), arcsec(h_calibrated)],
        [
            "calibrated / classic (He et al. 2011: 1/10 to 1/8)",
            ratio(classic, calibrated),
            ratio(h_classic, h_calibrated),
        ],
    ]
    headers = ["angular-distance deviation", "in-sample [arcsec]", "5-fold hold-out [arcsec]"]
    return Table(headers, rows, "eq. 13 deviation")


def _estimators_table(raw: dict[str, Any]) -> Table | None:
    estimators = _dict(raw.get("estimators"))
    if not estimators:
        return None
    truth_f = as_float(_dict(raw.get("truth")).get("focal_mm"))
    headers = ["estimator", "focal length [mm]", "principal point [px]"]
    if truth_f is not None:
        headers.append("focal error vs truth [um]")
    headers += ["He 2011 focal [mm]", "He 2011 principal point offset [px]"]
    rows = []
    for name, value in estimators.items():
        data = _dict(value)
        focal = as_float(data.get("focal_mm"))
        row = [name, focal, data.get("principal_point_px")]
        if truth_f is not None:
            row.append((focal - truth_f) * UM_PER_MM if focal is not None else None)
        paper_f, paper_pp = HE_ESTIMATORS.get(str(name), (None, None))
        rows.append(row + [paper_f, paper_pp])
    caption = "focal length and principal point by estimator (He et al. 2011 simulation beside)"
    return Table(headers, rows, caption)


def _distortion_truth_table(raw: dict[str, Any], run_title: str) -> Table | None:
    truth = _dict(raw.get("truth"))
    if not truth:
        return None
    rows = []
    # quantities the run estimated first, then the errors the analysis computed itself
    for key, true_value in sorted(truth.items(), key=lambda kv: kv[0] not in raw):
        estimate = raw.get(key)
        est, tru = as_float(estimate), as_float(true_value)
        diff = est - tru if est is not None and tru is not None else None
        if isinstance(estimate, list) and isinstance(true_value, list):
            pairs = zip(estimate, true_value)
            diffs = [
                as_float(a) - as_float(b)
                for a, b in pairs
                if None not in (as_float(a), as_float(b))
            ]
            diff = diffs if len(diffs) == len(estimate) else None
        rows.append([key, _short(estimate), _short(true_value), _short(diff)])
    headers = ["quantity", "estimate", "simulator truth", "estimate - truth"]
    caption = (
        f"camera model ({run_title}) vs the simulator's truth "
        "(rows without an estimate: the analysis's own)"
    )
    return Table(headers, rows, caption)


def _distortion_tables(raw: dict[str, Any]) -> list[Table | Note]:
    """The distortion section's main tables: the map, the split, the eq. 13 deviation."""
    direction_map = _direction_map_table(raw)
    tables: list[Table | Note] = [] if direction_map is None else [direction_map]
    tables.append(_split_table(raw))
    angular = _angular_distance_table(raw)
    if angular is not None:
        tables.append(angular)
    return tables


def _magnitude_surface(pixels_px: np.ndarray, magnitude_px: np.ndarray) -> Surface | None:
    x_lin = np.linspace(pixels_px[:, 0].min(), pixels_px[:, 0].max(), SURFACE_GRID)
    y_lin = np.linspace(pixels_px[:, 1].min(), pixels_px[:, 1].max(), SURFACE_GRID)
    x, y = np.meshgrid(x_lin, y_lin)
    try:
        z = griddata(pixels_px, magnitude_px, (x, y), method="linear")
        nearest = griddata(pixels_px, magnitude_px, (x, y), method="nearest")
    except (QhullError, ValueError):
        return None
    z = np.where(np.isfinite(z), z, nearest)
    title = "distortion magnitude [px] over the detector (x, y in px)"
    return Surface(x, y, z, title, "distortion [px]")


def distortion(run: RunData, prefix: str, content: RunContent) -> None:
    title, anchor = f"Distortion and camera model — {run.title}", f"{prefix}distortion"
    raw = run.results["distortion"]
    failed = _error_section(title, anchor, raw)
    if failed:
        content.sections.append(failed)
        return
    section = Section(title, _distortion_tables(raw), anchor)
    models = _models_table(raw)
    _appendix(
        content,
        f"Camera model comparison and identifiability — {run.title}",
        f"{prefix}models",
        [*([models] if models else []), *_identifiability_blocks(raw)],
    )
    estimators = _estimators_table(raw)
    _appendix(content, f"Focal length and principal point by estimator — {run.title}",
              f"{prefix}estimators", [estimators] if estimators else [])  # fmt: skip
    _appendix(
        content,
        f"Distortion: uncertainty budgets line by line — {run.title}",
        f"{prefix}distortion-budgets",
        budget_blocks(
            raw.get("uncertainty"),
            detailed=DETAILED_BUDGETS,
            units={f"coefficient_{name}": unit for name, unit in BROWN_UNITS.items()}
            if raw.get("model") in BROWN_MODELS
            else None,
        ),
    )
    truth_table = _distortion_truth_table(raw, run.title)
    if truth_table:
        content.truth.append(truth_table)
    arrays = run.arrays.get("distortion", {})
    pixels = _array(arrays, "pixels_px", 2, 2)
    displacement = _array(arrays, "displacement_px", 2, 2)
    usable = pixels is not None and displacement is not None and len(pixels) == len(displacement)
    if usable and np.isfinite(pixels).all() and np.isfinite(displacement).all():
        fig = plots.distortion_figure(pixels, displacement)
        _figure(content, section, f"{prefix}distortion", fig, "distortion map: measured - pinhole")
        residuals = {}
        for key in sorted(arrays):
            if key.startswith("residual_"):
                residual = _array(arrays, key, 2, 2)
                if residual is not None and len(residual) == len(pixels):
                    residuals[key[len("residual_") :]] = residual
        if residuals:
            fig = plots.residuals_figure(pixels, residuals)
            _figure(content, section, f"{prefix}residuals", fig, "residual maps per camera model")
        magnitude = np.hypot(displacement[:, 0], displacement[:, 1])
        surface = _magnitude_surface(pixels, magnitude) if len(pixels) >= 3 else None
        if surface is not None:
            content.surfaces[f"{prefix}distortion_3d"] = surface
            content.render_slots[f"{prefix}distortion_3d"] = section
    else:
        section.blocks.append(Note("no usable distortion arrays (results/distortion.npz)", "warn"))
    content.sections.append(section)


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
    """The scalar results of each section (no arrays), for summary.json."""
    figures = {name: _scalars(section) for name, section in run.results.items()}
    distortion_data = figures.get("distortion", {})
    for key in ("angular_distance_classic_rad", "angular_distance_calibrated_rad"):
        rad = as_float(distortion_data.get(key))
        if rad is not None:
            distortion_data[key.replace("_rad", "_arcsec")] = rad * ARCSEC_PER_RAD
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
