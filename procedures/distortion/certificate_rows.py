"""The distortion procedure's rows of the certificate summary (`distortion_figures`): the
pixel -> direction map, the camera model, f, the principal point, the coefficients and the
field's distortion, each ± U (k = 2). Every function tolerates a missing key or a wrong type."""

from __future__ import annotations

from typing import Any

from station.report import sections, summary
from station.report.html import DASH
from station.report.numbers import plain, value_with_u
from station.report.sections import BROWN_UNITS
from station.report.signoff import ARCSEC_PER_RAD

from .results import DirectionMap, DistortionResults, ModelScore, Region, finite


def region_spans(region: Region | None) -> tuple[Any, Any]:
    """(x, y) spans (low, high) px of `region`, None where not a finite pair."""
    if region is None:
        return None, None
    return sections.as_pair(region.x_px), sections.as_pair(region.y_px)


def _direction_map_rows(r: DistortionResults, notes: list[str]) -> list[list[Any]]:
    dmap = r.direction_map or DirectionMap()
    rms = finite(dmap.holdout_rms_px if dmap.holdout_rms_px is not None else r.holdout_rms_px)
    angle = finite(dmap.holdout_angle_rad)
    sigma = finite(r.model_score().holdout_sigma_px)
    big_u = 2 * sigma if sigma is not None else None
    rows: list[list[Any]] = []
    if rms is not None:
        text = value_with_u(rms, big_u, "px")
        if angle is not None:
            u_arcsec = big_u * angle / rms * ARCSEC_PER_RAD if big_u and rms else None
            text += f" = {value_with_u(angle * ARCSEC_PER_RAD, u_arcsec, 'arcsec')}"
        note = "5-fold hold-out, per coordinate; U from the finite sample (rms / √(2n))"
        if dmap.frame:
            note += f"; {dmap.frame} frame"
        rows.append(["pixel → direction map: hold-out residual", text, note])
    x, y = region_spans(dmap.validity_region_px or r.validity_region_px)
    if x is not None and y is not None:
        text = f"x {x[0]:.0f} – {x[1]:.0f} px, y {y[0]:.0f} – {y[1]:.0f} px"
        rows.append(["validity region of the map", text, "the measured field; no extrapolation"])
    return rows


def _model_row(r: DistortionResults) -> list[Any]:
    model = str(r.model or DASH)
    n_params = ((r.models or {}).get(model) or ModelScore()).n_params
    tie = r.model_selection or {}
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


def _focal_row(r: DistortionResults, budgets: dict[str, Any], notes: list[str]) -> list[Any]:
    """f ± U from its budget, else ± 2 fit sigma; marked where the gauge is not fixed."""
    focal = summary.budget_figure(budgets, "focal_mm", "focal length f", notes)
    if focal is None and finite(r.focal_mm) is not None:
        sigma = finite(r.focal_sigma_mm)
        focal = [
            "focal length f",
            value_with_u(r.focal_mm, 2 * sigma if sigma else None, "mm"),
            "U = 2 × the fit's standard error (no budget)",
        ]
    if focal and r.focal_gauge_dependent is True:
        focal[0] = "focal length f (gauge-dependent)"
        focal[2] = (
            "holds only with the principal point and misalignment below: the data do not fix "
            "the gauge (a mounting prior does); the map and the angles between stars hold in "
            "every gauge"
        )
    return focal


def _principal_point_figures(
    r: DistortionResults, budgets: dict[str, Any], notes: list[str]
) -> list[list[Any]]:
    """The principal point x, y ± U, or that it is not identified."""
    if r.principal_point_identified is False:
        return [
            [
                "principal point",
                "not identified",
                "the data fix the map, not its split into principal point and mounting "
                "(correlation > 0.99); to identify it, measure the mounting on the alignment "
                "cube and rerun with -p mounting_prior=... or [mounting]",
            ]
        ]
    rows = []
    values, sigmas = r.principal_point_px, r.principal_point_sigma_px
    for i, axis in enumerate(("x", "y")):
        label = f"principal point {axis}"
        row = summary.budget_figure(budgets, f"principal_point_{axis}_px", label, notes)
        if row is None and isinstance(values, list) and len(values) == 2:
            sigma = finite(sigmas[i]) if isinstance(sigmas, list) and len(sigmas) == 2 else None
            text = value_with_u(values[i], 2 * sigma if sigma else None, "px")
            row = [f"principal point {axis}", text, "U = 2 × the fit's standard error (no budget)"]
        if row:
            rows.append(row)
    return rows


def _coefficient_rows(
    r: DistortionResults, budgets: dict[str, Any], notes: list[str]
) -> list[list[Any]]:
    """The Brown coefficients ± U (radial, decentring), or how many another model has."""
    coefficients = [k[len("coefficient_") :] for k in budgets if k.startswith("coefficient_")]
    if coefficients and set(coefficients) <= set(BROWN_UNITS):
        rows = []
        for kind, names in (("radial", ("k1", "k2", "k3")), ("decentring", ("p1", "p2", "p3"))):
            parts, dofs = [], set()
            for name in (n for n in names if n in coefficients):
                budget = dict(
                    sections.as_dict(budgets[f"coefficient_{name}"]),
                    unit=BROWN_UNITS[name],
                )
                row = summary.budget_figure({name: budget}, name, f"distortion {name}", notes)
                if row:
                    parts.append(f"{name} {row[1]}")
                    dofs.add(row[2])
            if parts:
                note = f"{', '.join(sorted(dofs))} each; He et al. 2011 eq. 8, mm about the pp"
                rows.append([f"distortion, {kind}", ";  ".join(parts), note])
        return rows
    if coefficients:
        return [
            [
                "distortion coefficients",
                f"{len(coefficients)} coefficients of the {r.model} model",
                "each with its U in the distortion budgets appendix and in calibration.json",
            ]
        ]
    return []


def _field_rows(r: DistortionResults, budgets: dict[str, Any], notes: list[str]) -> list[list]:
    """The distortion's RMS and maximum over the field ± U, and the eq. 13 deviation."""
    rows = []
    parts, dofs = [], set()
    for key, label in (("distortion_map_rms_px", "RMS"), ("distortion_map_max_px", "max")):
        row = summary.budget_figure(budgets, key, f"distortion {label} over the field", notes)
        if row:
            parts.append(f"{label} {row[1]}")
            dofs.add(row[2])
    if parts:
        rows.append(["distortion over the field", ";  ".join(parts), ", ".join(sorted(dofs))])
    classic = finite(r.angular_distance_classic_rad)
    calibrated = finite(r.angular_distance_calibrated_rad)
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


def distortion_figures(raw: dict[str, Any], notes: list[str]) -> list[list[Any]]:
    """The certificate summary's rows of a distortion section.

    Parameters
    ----------
    raw : dict
        The ``distortion`` results section (read through `DistortionResults`).
    notes : list of str
        Appended to: one line for each figure whose U exceeds its value, saying why.

    Returns
    -------
    list of [label, value ± U (k = 2), note]
        The map, the model, f, the principal point, the coefficients, the field, eq. 13.
    """
    r = DistortionResults.from_json(raw)
    budgets = r.budgets.budgets or {}
    rows = _direction_map_rows(r, notes)
    rows.append(_model_row(r))
    focal = _focal_row(r, budgets, notes)
    if focal:
        rows.append(focal)
    rows += _principal_point_figures(r, budgets, notes)
    rows += _coefficient_rows(r, budgets, notes)
    return rows + _field_rows(r, budgets, notes)
