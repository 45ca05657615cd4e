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
from station.report.html import Image, Note, Section, Table
from station.report.render3d import Surface
from station.report.rundata import ReportedProcedure, RunData, error_text, error_traceback
from station.report.signoff import ARCSEC_PER_RAD, UM_PER_MM, as_float

# Cao et al. 2019, systematic S-curve RMS in px (defocus 0.6 lambda simulation; lab experiment).
CAO_SIMULATION_PX = {"cog": 0.040, "resampling": 0.006}
CAO_LAB_PX = {"cog": 0.148, "cog+sine": 0.024, "resampling": 0.008}
# He et al. 2011, simulation section 5: focal length (mm) and principal point (px) per estimator.
HE_ESTIMATORS = {
    "lms_raw": (51.5820, (-30.9, -2.0)),
    "ekf_raw": (51.5813, (-28.0, -2.2)),
    "lms_corrected": (51.5031, None),
    "ekf_corrected": (51.5022, None),
}
MAX_TABLE_ROWS = 64
DETAILED_BUDGETS = (
    "focal_mm",
    "principal_point_x_px",
    "principal_point_y_px",
    "distortion_map_rms_px",
    "distortion_map_max_px",
)
SURFACE_GRID = 80


@dataclass
class RunContent:
    """What one run adds to a report; figure and surface names are safe file stems."""

    sections: list[Section] = field(default_factory=list)
    figures: dict[str, bytes] = field(default_factory=dict)
    surfaces: dict[str, Surface] = field(default_factory=dict)
    render_slots: dict[str, Section] = field(default_factory=dict)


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
    rows = [
        ["oversampling M", raw.get("oversampling")],
        ["window [px]", raw.get("window_px")],
        ["reference centroid (x, y) [px]", raw.get("centroid_px")],
        ["energy above the grid Nyquist", raw.get("energy_above_nyquist")],
        ["M sufficient", raw.get("m_sufficient")],
        ["recommended M", raw.get("recommended_m")],
    ]
    section.blocks.append(Table(["quantity", "value"], rows, "reference ePSF"))
    section.blocks.extend(_registration_blocks(raw))
    truth = _dict(raw.get("truth"))
    offsets_table = _offsets_table(raw, truth)
    if offsets_table:
        section.blocks.append(offsets_table)
    if truth:
        rows = [[key, _short(raw.get(key)), _short(value)] for key, value in truth.items()]
        section.blocks.append(Table(["quantity", "estimate", "simulator truth"], rows, "vs truth"))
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
    algorithms = _dict(raw.get("algorithms"))
    truth = _dict(raw.get("truth"))
    paper = _dict(raw.get("paper"))
    default = raw.get("default_algorithm")
    headers = ["algorithm", "RMS x [px]", "RMS y [px]", "PV x [px]", "PV y [px]"]
    headers += ["random x [px]", "random y [px]"]
    with_bad = any("bad_windows" in _dict(v) for v in algorithms.values())
    if with_bad:
        headers.append("rejected windows")
    if truth:
        headers += ["truth RMS x [px]", "truth RMS y [px]"]
    headers += ["Cao 2019 simulation [px]", "Cao 2019 lab [px]"]
    if paper:
        headers.append("paper value given by the run [px]")
    rows = []
    for name, value in algorithms.items():
        row_data = _dict(value)
        label = f"{name} (default)" if name == default else name
        row = [label] + [as_float(row_data.get(k)) for k in ("rms_x_px", "rms_y_px", "pv_x_px")]
        row += [as_float(row_data.get(k)) for k in ("pv_y_px", "random_x_px", "random_y_px")]
        if with_bad:
            row.append(row_data.get("bad_windows"))
        if truth:
            t = _dict(truth.get(name))
            row += [as_float(t.get("rms_x_px")), as_float(t.get("rms_y_px"))]
        key = _paper_key(str(name))
        row += [CAO_SIMULATION_PX.get(key), CAO_LAB_PX.get(key)]
        if paper:
            row.append(as_float(paper.get(name, paper.get(key))))
        rows.append(row)
    caption = (
        "S-curve errors per algorithm beside Cao et al. 2019 (systematic RMS, one value per "
        "algorithm; simulation at defocus 0.6 lambda, lab with 3.75 um pixels)"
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
    section = Section(title, [_rms_table(raw)], anchor)
    section.blocks += _cramer_rao_blocks(raw)
    section.blocks += _default_choice_blocks(raw)
    section.blocks += budget_blocks(raw.get("uncertainty"), algorithm=raw.get("default_algorithm"))
    truth_table = _scurve_truth_table(raw)
    if truth_table:
        section.blocks.append(truth_table)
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
    if resid is not None and resid.size:
        m = as_float(_dict(raw.get("epsf_model_fit")).get("oversampling")) or 1
        fig = plots.fit_residual_figure(resid, int(m), "epsf_model: reference fit residual")
        caption = "reference ePSF minus the chosen pupil model, in noise sigma per sample"
        _figure(content, section, f"{prefix}scurve_model_residual", fig, caption)
    truth_errors = _per_algorithm(arrays, "truth_err_", offsets)
    if offsets is not None and truth_errors:
        title = "S-curves against the simulator's true spot position"
        fig = plots.scurve_figure(offsets, truth_errors, title)
        caption = "simulator truth: centroid error against the true spot position"
        _figure(content, section, f"{prefix}scurve_truth", fig, caption)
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


def _direction_map_table(raw: dict[str, Any]) -> Table | None:
    """The identified product first: the pixel -> direction map, its frame and hold-out error."""
    dmap = _dict(raw.get("direction_map"))
    if not dmap:
        return None
    angle = as_float(dmap.get("holdout_angle_rad"))
    region = _dict(dmap.get("validity_region_px"))
    rows = [
        ["frame", f"{dmap.get('frame')}: {dmap.get('frame_meaning')}"],
        ["hold-out residual RMS [px]", dmap.get("holdout_rms_px")],
        ["hold-out residual RMS [arcsec]", angle * ARCSEC_PER_RAD if angle is not None else None],
        ["validity region x, y [px]", [region.get("x"), region.get("y")]],
        ["grid", dmap.get("grid")],
    ]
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


def _distortion_tables(raw: dict[str, Any]) -> list[Table | Note]:
    truth = _dict(raw.get("truth"))
    truth_f = as_float(truth.get("focal_mm"))
    pp_rows = [
        ["principal point (x, y) [px]", raw.get("principal_point_px")],
        ["principal point 1-sigma [px]", raw.get("principal_point_sigma_px")],
    ]
    if raw.get("principal_point_identified") is False:
        pp_rows = [
            ["principal point", "not identified (see identifiability)"],
            [
                "gauge-dependent principal point, valid only with the misalignment below [px]",
                raw.get("principal_point_px"),
            ],
        ]
    rows = [
        ["model", raw.get("model")],
        ["focal length [mm]", raw.get("focal_mm")],
        ["focal length 1-sigma [mm]", raw.get("focal_sigma_mm")],
        *pp_rows,
        ["misalignment (u, v, w) [deg]", raw.get("misalignment_deg")],
        ["principal point from rotation [px]", raw.get("principal_point_rotation_px")],
        ["residual RMS [px]", raw.get("residual_rms_px")],
        ["hold-out residual RMS [px]", raw.get("holdout_rms_px")],
    ]
    direction_map = _direction_map_table(raw)
    tables: list[Table | Note] = [] if direction_map is None else [direction_map]
    tables.append(Table(["quantity", "value"], rows, "parameter split (camera model)"))
    tables += _identifiability_blocks(raw)
    models = _dict(raw.get("models"))
    if models:
        keys = ["holdout_rms_px", "residual_rms_px"]
        keys += sorted({k for m in models.values() for k in _dict(m)} - set(keys))
        rows = []
        for name, value in models.items():
            data = _dict(value)
            label = f"{name} (chosen)" if name == raw.get("model") else name
            rows.append([label] + [data.get(k) for k in keys])
        tables.append(Table(["model", *keys], rows, "camera models compared"))
    classic = as_float(raw.get("angular_distance_classic_rad"))
    calibrated = as_float(raw.get("angular_distance_calibrated_rad"))
    if classic is not None or calibrated is not None:
        held = _dict(raw.get("angular_distance_holdout_rad"))
        h_classic, h_calibrated = as_float(held.get("classic")), as_float(held.get("calibrated"))

        def ratio(a, b):
            return b / a if a and b is not None else None

        def arcsec(value):
            return value * ARCSEC_PER_RAD if value is not None else None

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
        tables.append(Table(headers, rows, "eq. 13 deviation"))
    estimators = _dict(raw.get("estimators"))
    if estimators:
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
        tables.append(Table(headers, rows, caption))
    if truth:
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
            rows.append([key, estimate, true_value, diff])
        headers = ["quantity", "estimate", "simulator truth", "estimate - truth"]
        caption = (
            "camera model vs the simulator's truth (rows without an estimate: the analysis's own)"
        )
        tables.append(Table(headers, rows, caption))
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
    section.blocks += budget_blocks(raw.get("uncertainty"), detailed=DETAILED_BUDGETS)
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


def _details(run: RunData) -> Section | None:
    blocks: list[Table | Image | Note] = []
    params = _dict(run.meta.get("params"))
    if params:
        rows = [
            [name, _dict(p).get("value", p), _dict(p).get("unit")] for name, p in params.items()
        ]
        blocks.append(Table(["parameter", "value", "unit"], rows, "procedure parameters"))
    bench = _dict(run.meta.get("bench"))
    if bench:
        blocks.append(Table(["item", "value"], [[k, v] for k, v in bench.items()], "bench"))
    truth = _dict(run.meta.get("truth"))
    if truth:
        rows = [[k, v] for k, v in truth.items()]
        blocks.append(Table(["quantity", "value"], rows, "simulated bench: the simulator's truth"))
    if not blocks:
        return None
    return Section(f"Run details — {run.title}", blocks)  # not in the page's navigation


def run_content(run: RunData, prefix: str, procedures: Sequence[ReportedProcedure]) -> RunContent:
    """Sections, figures and 3-D surfaces of one run (`prefix` keeps names unique).

    Each of `procedures` whose results section the run holds adds it with its own
    `report_section`, in the order given; the other sections are listed as not plotted.
    """
    content = RunContent()
    details = _details(run)
    if details:
        content.sections.append(details)
    built = set()
    for procedure in procedures:
        if procedure.name in run.results and procedure.report_section is not None:
            procedure.report_section(run, prefix, content)
            built.add(procedure.name)
    others = [name for name in run.results if name not in built]
    if others:
        rows = [[name, _dict(run.results[name]).get("error", "present")] for name in others]
        note = Table(["section", "content"], rows, "other results sections (not plotted)")
        content.sections.append(Section(f"Other results — {run.title}", [note]))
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
