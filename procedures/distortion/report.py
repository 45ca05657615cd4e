"""The distortion procedure's report: its section (the map, the split, eq. 13, the models, the
estimators, the budgets, the figures and the 3-D surface) and its rows of the certificate
summary. Every function tolerates a missing key, a wrong type or an empty array."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.interpolate import griddata
from scipy.spatial import QhullError

from station.report import plots
from station.report.budget import budget_blocks
from station.report.html import DASH, Note, Section, Table
from station.report.numbers import finite, plain, value_with_u
from station.report.render3d import Surface
from station.report.rundata import RunData
from station.report.sections import (
    BROWN_UNITS,
    RunContent,
    _appendix,
    _array,
    _budgets,
    _dict,
    _error_section,
    _figure,
    _pair,
    _short,
    _vu,
)
from station.report.signoff import ARCSEC_PER_RAD, UM_PER_MM, as_float
from station.report.summary import _budget_figure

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
BROWN_MODELS = ("brown", "partition", "brown+spline")  # the models with eq. 8 coefficients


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


def distortion_section(run: RunData, prefix: str, content: RunContent) -> None:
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


# --- the certificate summary's rows -------------------------------------------------------


def _direction_map_rows(raw: dict[str, Any], notes: list[str]) -> list[list[Any]]:
    dmap = _dict(raw.get("direction_map"))
    model = str(raw.get("model") or "")
    score = _dict(_dict(raw.get("models")).get(model))
    rms = finite(dmap.get("holdout_rms_px", raw.get("holdout_rms_px")))
    angle = finite(dmap.get("holdout_angle_rad"))
    sigma = finite(score.get("holdout_sigma_px"))
    big_u = 2 * sigma if sigma is not None else None
    rows: list[list[Any]] = []
    if rms is not None:
        text = value_with_u(rms, big_u, "px")
        if angle is not None:
            u_arcsec = big_u * angle / rms * ARCSEC_PER_RAD if big_u and rms else None
            text += f" = {value_with_u(angle * ARCSEC_PER_RAD, u_arcsec, 'arcsec')}"
        note = "5-fold hold-out, per coordinate; U from the finite sample (rms / √(2n))"
        if dmap.get("frame"):
            note += f"; {dmap.get('frame')} frame"
        rows.append(["pixel → direction map: hold-out residual", text, note])
    region = _dict(dmap.get("validity_region_px") or raw.get("validity_region_px"))
    x, y = _span(region.get("x")), _span(region.get("y"))
    if x is not None and y is not None:
        text = f"x {x[0]:.0f} – {x[1]:.0f} px, y {y[0]:.0f} – {y[1]:.0f} px"
        rows.append(["validity region of the map", text, "the measured field; no extrapolation"])
    return rows


def _span(value: Any) -> tuple[float, float] | None:
    if isinstance(value, list) and len(value) == 2:
        low, high = finite(value[0]), finite(value[1])
        if low is not None and high is not None:
            return low, high
    return None


def _model_row(raw: dict[str, Any]) -> list[Any]:
    model = str(raw.get("model") or DASH)
    score = _dict(_dict(raw.get("models")).get(model))
    tie = _dict(raw.get("model_selection"))
    n_params = score.get("n_params")
    text = f"{model}" + (f" ({n_params} parameters)" if isinstance(n_params, int) else "")
    if tie.get("model_stated"):
        note = "stated by the operator (-p model=...)"
    elif tie:
        tied = [str(t) for t in tie.get("tied") or []]
        note = (
            f"fewest parameters among the {len(tied)} models tied with the best hold-out "
            f"({', '.join(tied)}; tie = {plain(tie.get('equally_good_sigmas'), '', 2)} σ)"
            if len(tied) > 1
            else "lowest hold-out residual, no tie"
        )
    else:
        note = "lowest hold-out residual"
    return ["camera model", text, note]


def distortion_figures(raw: dict[str, Any], notes: list[str]) -> list[list[Any]]:
    """Rows of the distortion section: map, model, f, principal point, coefficients, eq. 13."""
    budgets = _dict(_dict(raw.get("uncertainty")).get("budgets"))
    rows = _direction_map_rows(raw, notes)
    rows.append(_model_row(raw))
    focal = _budget_figure(budgets, "focal_mm", "focal length f", notes)
    if focal is None and finite(raw.get("focal_mm")) is not None:
        sigma = finite(raw.get("focal_sigma_mm"))
        focal = [
            "focal length f",
            value_with_u(raw.get("focal_mm"), 2 * sigma if sigma else None, "mm"),
            "U = 2 × the fit's standard error (no budget)",
        ]
    if focal and raw.get("focal_gauge_dependent") is True:
        focal[0] = "focal length f (gauge-dependent)"
        focal[2] = (
            "holds only with the principal point and misalignment below: the data do not fix "
            "the gauge (a mounting prior does); the map and the angles between stars hold in "
            "every gauge"
        )
    if focal:
        rows.append(focal)
    if raw.get("principal_point_identified") is False:
        rows.append(
            [
                "principal point",
                "not identified",
                "the data fix the map, not its split into principal point and mounting "
                "(correlation > 0.99); to identify it, measure the mounting on the alignment "
                "cube and rerun with -p mounting_prior=... or [mounting]",
            ]
        )
    else:
        values = raw.get("principal_point_px")
        sigmas = raw.get("principal_point_sigma_px")
        for i, axis in enumerate(("x", "y")):
            row = _budget_figure(
                budgets, f"principal_point_{axis}_px", f"principal point {axis}", notes
            )
            if row is None and isinstance(values, list) and len(values) == 2:
                sigma = finite(sigmas[i]) if isinstance(sigmas, list) and len(sigmas) == 2 else None
                text = value_with_u(values[i], 2 * sigma if sigma else None, "px")
                row = [
                    f"principal point {axis}",
                    text,
                    "U = 2 × the fit's standard error (no budget)",
                ]
            if row:
                rows.append(row)
    coefficients = [k[len("coefficient_") :] for k in budgets if k.startswith("coefficient_")]
    if coefficients and set(coefficients) <= set(BROWN_UNITS):
        for kind, names in (("radial", ("k1", "k2", "k3")), ("decentring", ("p1", "p2", "p3"))):
            parts, dofs = [], set()
            for name in (n for n in names if n in coefficients):
                budget = dict(_dict(budgets[f"coefficient_{name}"]), unit=BROWN_UNITS[name])
                row = _budget_figure({name: budget}, name, f"distortion {name}", notes)
                if row:
                    parts.append(f"{name} {row[1]}")
                    dofs.add(row[2])
            if parts:
                note = f"{', '.join(sorted(dofs))} each; He et al. 2011 eq. 8, mm about the pp"
                rows.append([f"distortion, {kind}", ";  ".join(parts), note])
    elif coefficients:
        rows.append(
            [
                "distortion coefficients",
                f"{len(coefficients)} coefficients of the {raw.get('model')} model",
                "each with its U in the distortion budgets appendix and in calibration.json",
            ]
        )
    parts, dofs = [], set()
    for key, label in (("distortion_map_rms_px", "RMS"), ("distortion_map_max_px", "max")):
        row = _budget_figure(budgets, key, f"distortion {label} over the field", notes)
        if row:
            parts.append(f"{label} {row[1]}")
            dofs.add(row[2])
    if parts:
        rows.append(["distortion over the field", ";  ".join(parts), ", ".join(sorted(dofs))])
    classic = finite(raw.get("angular_distance_classic_rad"))
    calibrated = finite(raw.get("angular_distance_calibrated_rad"))
    if calibrated is not None:
        text = plain(calibrated * ARCSEC_PER_RAD, "arcsec", 3)
        note = "He et al. 2011 eq. 13, in-sample"
        if classic:
            note += (
                f"; classic (no distortion) {plain(classic * ARCSEC_PER_RAD, 'arcsec', 3)}, "
                f"ratio {plain(calibrated / classic, '', 2)}"
            )
        rows.append(["angular-distance deviation", text, note])
    return rows
