"""The distortion procedure's report section: the map, the split, eq. 13, the models, the
estimators, the budgets, the figures and the 3-D surface (its rows of the certificate summary:
`certificate_rows`). Every function tolerates a missing key, a wrong type or an empty array."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.interpolate import griddata
from scipy.spatial import QhullError

from station.report import plots, sections
from station.report.budget import budget_blocks
from station.report.html import DASH, Note, Section, Table
from station.report.numbers import plain, value_with_u
from station.report.render3d import Surface
from station.report.rundata import RunData
from station.report.sections import BROWN_UNITS, RunContent
from station.report.signoff import ARCSEC_PER_RAD, UM_PER_MM, as_float

from .certificate_rows import region_spans
from .results import DistortionResults, Estimate, ModelScore, finite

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


def _direction_map_table(r: DistortionResults) -> Table | None:
    """The identified product first: the pixel -> direction map, its frame and hold-out error."""
    dmap = r.direction_map
    if dmap is None:
        return None
    angle = dmap.holdout_angle_rad
    x, y = region_spans(dmap.validity_region_px)
    rows = [
        ["frame", f"{dmap.frame}: {dmap.frame_meaning}"],
        ["hold-out residual RMS", plain(dmap.holdout_rms_px, "px")],
        ["hold-out residual RMS (angle)", plain(angle and angle * ARCSEC_PER_RAD, "arcsec")],
        [
            "validity region",
            DASH if x is None or y is None else
            f"x {x[0]:.0f} – {x[1]:.0f} px, y {y[0]:.0f} – {y[1]:.0f} px",
        ],
        ["grid", dmap.grid],
    ]  # fmt: skip
    return Table(["quantity", "value"], rows, "pixel -> direction map (the identified product)")


def _identifiability_blocks(r: DistortionResults) -> list[Table | Note]:
    """Identifiability of the parameter split in numbers and in plain words."""
    ident = r.identifiability or {}
    if not ident:
        return []
    identified = r.principal_point_identified
    spread = r.model_selection_spread or {}
    pairs = [
        f"{' / '.join(map(str, sections.as_dict(p).get('parameters', [])))}: "
        f"{as_float(sections.as_dict(p).get('correlation')) or 0.0:+.6f}"
        for p in ident.get("degenerate_pairs") or []
    ]
    null = sections.as_dict(ident.get("near_null_direction"))
    rows = [
        ["principal point identified", identified],
        ["why", r.principal_point_identification],
        ["largest |correlation| principal point / misalignment",
         ident.get("pp_misalignment_max_abs_correlation")],
        ["degenerate pairs (|rho| > 0.99)", "; ".join(pairs) or "none"],
        ["condition number of the normal matrix (equilibrated)", ident.get("condition_number")],
        ["near-null direction (equilibrated units)",
         ", ".join(f"{k} {as_float(v) or 0.0:+.2f}" for k, v in null.items()) or "-"],
        ["models fitting the hold-out equally well", ", ".join(spread.get("models") or [])],
        ["their largest focal-length difference [mm]", spread.get("focal_mm")],
        ["their largest principal-point difference [px]", spread.get("principal_point_px")],
        ["mounting prior", r.mounting_prior or "none"],
    ]  # fmt: skip
    blocks: list[Table | Note] = [Table(["quantity", "value"], rows, "identifiability")]
    if identified is False:
        blocks.append(Note(NOT_IDENTIFIED, "warn"))
    return blocks


NOT_IDENTIFIED = (
    "The principal point is NOT identified by these data. The star positions fix the "
    "pixel -> direction map (above) but not how it splits into a principal point and "
    "a mounting misalignment: moving the principal point by d px and turning the "
    "mounting by d pitch / f images every star alike, and only the perspective "
    "keystone, which prism, tilt and decentring terms of a lens absorb, tells them "
    "apart. A principal point delivered without its misalignment would carry a "
    "boresight error. To identify it, measure the sensor's mounting attitude on its "
    "alignment cube (theodolite or autocollimator) and rerun the analysis with "
    "-p mounting_prior='u,v,w;sigma_arcsec' or a [mounting] config section."
)


def _pair_with_u(values: Any, budgets: dict[str, Any], keys: tuple[str, str]) -> str:
    """``(x ± U, y ± U) px`` from the budgets `keys`."""
    pair = sections.as_pair(values)
    if pair is None:
        return DASH
    return (
        "("
        + ", ".join(sections.value_with_budget_u(budgets, k, v, "") for k, v in zip(keys, pair))
        + ") px"
    )


def _principal_point_rows(r: DistortionResults, budgets: dict[str, Any]) -> list[list[Any]]:
    """The principal point with U, or "not identified" and the gauge-dependent value."""
    pp_keys = ("principal_point_x_px", "principal_point_y_px")
    if r.principal_point_identified is False:
        return [
            ["principal point", "not identified (see identifiability)"],
            [
                "gauge-dependent principal point, valid only with the misalignment below",
                _pair_with_u(r.principal_point_px, budgets, pp_keys),
            ],
        ]
    sigma = sections.as_pair(r.principal_point_sigma_px)
    return [
        ["principal point (x, y)", _pair_with_u(r.principal_point_px, budgets, pp_keys)],
        [
            "principal point 1-sigma (fit)",
            DASH if sigma is None else f"({plain(sigma[0], '', 2)}, {plain(sigma[1], '', 2)}) px",
        ],
    ]  # fmt: skip


def _split_table(r: DistortionResults) -> Table:
    """The parameter split (camera model) with U (k = 2) where a budget gives it."""
    budgets = r.budgets.budgets or {}
    misalignment = r.misalignment_deg
    mis = (
        "(" + ", ".join(plain(v, "", 4) for v in misalignment) + ") deg"
        if isinstance(misalignment, list) and all(as_float(v) is not None for v in misalignment)
        else DASH
    )
    rotation = sections.as_pair(r.principal_point_rotation_px)
    rows = [
        ["model", r.model],
        ["focal length f", sections.value_with_budget_u(budgets, "focal_mm", r.focal_mm, "mm")],
        ["focal length 1-sigma (fit)", plain(r.focal_sigma_mm, "mm", 2)],
        *_principal_point_rows(r, budgets),
        ["misalignment (u, v, w)", mis],
        [
            "principal point from rotation",
            DASH if rotation is None else f"({rotation[0]:.1f}, {rotation[1]:.1f}) px",
        ],
        ["residual RMS", plain(r.residual_rms_px, "px")],
        ["hold-out residual RMS", plain(r.holdout_rms_px, "px")],
    ]  # fmt: skip
    coefficients = [
        [f"distortion {name}", sections.value_with_budget_u(budgets, key, b.get("value"), unit)]
        for name, unit in BROWN_UNITS.items()
        if (b := r.budgets.budget(key := f"coefficient_{name}"))
    ]
    return Table(["quantity", "value"], rows + coefficients, "parameter split (camera model)")


def _model_marks(name: str, r: DistortionResults, tie: dict[str, Any]) -> str:
    """Chosen, lowest hold-out, tied: how model `name` stands in the selection."""
    marks = []
    if name == r.model:
        marks.append("chosen")
    if name == tie.get("lowest_holdout"):
        marks.append("lowest hold-out")
    if name in set(tie.get("tied") or []):
        marks.append("tied")
    return ", ".join(marks) or DASH


def _models_table(r: DistortionResults) -> Table | None:
    """Every candidate's hold-out ± its standard error, its parameters, the tie marked."""
    if not r.models:
        return None
    tie = r.model_selection or {}
    rows = []
    for name, score in r.models.items():
        score = score or ModelScore()
        sigma, holdout = finite(score.holdout_sigma_px), finite(score.holdout_rms_px)
        if holdout is None:
            text = DASH
        elif sigma:
            text = value_with_u(holdout, sigma, "px")
        else:
            text = plain(holdout, "px")
        rows.append(
            [
                name,
                text,
                plain(score.residual_rms_px, "px"),
                score.n_params,
                _model_marks(name, r, tie),
                score.status,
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


def _angular_distance_table(r: DistortionResults) -> Table | None:
    classic = finite(r.angular_distance_classic_rad)
    calibrated = finite(r.angular_distance_calibrated_rad)
    if classic is None and calibrated is None:
        return None
    held = r.angular_distance_holdout_rad or {}
    h_classic, h_calibrated = finite(held.get("classic")), finite(held.get("calibrated"))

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


def _estimators_table(r: DistortionResults) -> Table | None:
    if not r.estimators:
        return None
    truth_f = finite(r.truth.focal_mm) if r.truth else None
    headers = ["estimator", "focal length [mm]", "principal point [px]"]
    if truth_f is not None:
        headers.append("focal error vs truth [um]")
    headers += ["He 2011 focal [mm]", "He 2011 principal point offset [px]"]
    rows = []
    for name, estimate in r.estimators.items():
        estimate = estimate or Estimate()
        focal = finite(estimate.focal_mm)
        row = [name, focal, estimate.principal_point_px]
        if truth_f is not None:
            row.append((focal - truth_f) * UM_PER_MM if focal is not None else None)
        paper_f, paper_pp = HE_ESTIMATORS.get(str(name), (None, None))
        rows.append(row + [paper_f, paper_pp])
    caption = "focal length and principal point by estimator (He et al. 2011 simulation beside)"
    return Table(headers, rows, caption)


def _difference(estimate: Any, true_value: Any) -> Any:
    """estimate - truth: a number, a list of numbers (all finite), else None."""
    est, tru = as_float(estimate), as_float(true_value)
    diff = est - tru if est is not None and tru is not None else None
    if isinstance(estimate, list) and isinstance(true_value, list):
        pairs = zip(estimate, true_value)
        diffs = [
            as_float(a) - as_float(b) for a, b in pairs if None not in (as_float(a), as_float(b))
        ]
        diff = diffs if len(diffs) == len(estimate) else None
    return diff


def _distortion_truth_table(r: DistortionResults, run_title: str) -> Table | None:
    truth = {k: v for k, v in (r.truth.to_json() if r.truth else {}).items() if v is not None}
    if not truth:
        return None
    estimated = {"focal_mm": r.focal_mm, "principal_point_px": r.principal_point_px}
    estimated = {k: v for k, v in estimated.items() if v is not None}
    rows = []
    # quantities the run estimated first, then the errors the analysis computed itself
    for key, true_value in sorted(sorted(truth.items()), key=lambda kv: kv[0] not in estimated):
        estimate = estimated.get(key)
        diff = _difference(estimate, true_value)
        rows.append(
            [
                key,
                sections.short_value(estimate),
                sections.short_value(true_value),
                sections.short_value(diff),
            ]
        )
    headers = ["quantity", "estimate", "simulator truth", "estimate - truth"]
    caption = (
        f"camera model ({run_title}) vs the simulator's truth "
        "(rows without an estimate: the analysis's own)"
    )
    return Table(headers, rows, caption)


def _distortion_tables(r: DistortionResults) -> list[Table | Note]:
    """The distortion section's main tables: the map, the split, the eq. 13 deviation."""
    direction_map = _direction_map_table(r)
    tables: list[Table | Note] = [] if direction_map is None else [direction_map]
    tables.append(_split_table(r))
    angular = _angular_distance_table(r)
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


def _appendices(r: DistortionResults, run: RunData, prefix: str, content: RunContent) -> None:
    """The collapsed appendices: models and identifiability, estimators, budgets; the truth."""
    models = _models_table(r)
    sections.add_appendix(
        content,
        f"Camera model comparison and identifiability — {run.title}",
        f"{prefix}models",
        [*([models] if models else []), *_identifiability_blocks(r)],
    )
    estimators = _estimators_table(r)
    sections.add_appendix(content, f"Focal length and principal point by estimator — {run.title}",
              f"{prefix}estimators", [estimators] if estimators else [])  # fmt: skip
    sections.add_appendix(
        content,
        f"Distortion: uncertainty budgets line by line — {run.title}",
        f"{prefix}distortion-budgets",
        budget_blocks(
            r.uncertainty.to_json() if r.uncertainty else None,
            detailed=DETAILED_BUDGETS,
            units={f"coefficient_{name}": unit for name, unit in BROWN_UNITS.items()}
            if r.model in BROWN_MODELS
            else None,
        ),
    )
    truth_table = _distortion_truth_table(r, run.title)
    if truth_table:
        content.truth.append(truth_table)


def _figures(run: RunData, prefix: str, content: RunContent, section: Section) -> None:
    """The distortion map and residual figures and the 3-D magnitude surface."""
    arrays = run.arrays.get("distortion", {})
    pixels = sections.float_array(arrays, "pixels_px", 2, 2)
    displacement = sections.float_array(arrays, "displacement_px", 2, 2)
    usable = pixels is not None and displacement is not None and len(pixels) == len(displacement)
    if not (usable and np.isfinite(pixels).all() and np.isfinite(displacement).all()):
        section.blocks.append(Note("no usable distortion arrays (results/distortion.npz)", "warn"))
        return
    fig = plots.distortion_figure(pixels, displacement)
    sections.add_figure(
        content, section, f"{prefix}distortion", fig, "distortion map: measured - pinhole"
    )
    residuals = {}
    for key in sorted(arrays):
        if key.startswith("residual_"):
            residual = sections.float_array(arrays, key, 2, 2)
            if residual is not None and len(residual) == len(pixels):
                residuals[key[len("residual_") :]] = residual
    if residuals:
        fig = plots.residuals_figure(pixels, residuals)
        sections.add_figure(
            content, section, f"{prefix}residuals", fig, "residual maps per camera model"
        )
    magnitude = np.hypot(displacement[:, 0], displacement[:, 1])
    surface = _magnitude_surface(pixels, magnitude) if len(pixels) >= 3 else None
    if surface is not None:
        content.surfaces[f"{prefix}distortion_3d"] = surface
        content.render_slots[f"{prefix}distortion_3d"] = section


def distortion_section(run: RunData, prefix: str, content: RunContent) -> None:
    """Add the distortion section of `run` (its tables, appendices and figures) to `content`.

    Parameters
    ----------
    run : RunData
        The run; its ``distortion`` results section is read through `DistortionResults`.
    prefix : str
        Keeps anchors and figure names unique in a report of several runs.
    content : RunContent
        What the run adds to the report; appended to.
    """
    title, anchor = f"Distortion and camera model — {run.title}", f"{prefix}distortion"
    r = sections.read_results(
        run, "distortion", content, title, anchor, DistortionResults.from_json
    )
    if r is None:
        return
    section = Section(title, _distortion_tables(r), anchor)
    _appendices(r, run, prefix, content)
    _figures(run, prefix, content, section)
    content.sections.append(section)
