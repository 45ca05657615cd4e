"""Uncertainty budgets of the camera model (sensor mount; method: docs/results.md, "Uncertainty").

Camera model (sensor mount). One control point scatters about the model by ``u_point`` per
coordinate; its parts are the centroid noise (A), the stage's angular repeatability ``r`` and the
collimation error ``a`` (B, each moving the star by ``f r / pitch`` px), and the model residual (A):
what the larger of the in-sample scatter (`point_sigma_px`) and the k-fold hold-out RMS leaves
unexplained. The fit's standard error of a quantity q is ``sigma_q`` for a point scatter of
`point_sigma_px`, so each part enters q with the sensitivity ``c_q = sigma_q / point_sigma_px``
(independent point errors propagate linearly through the fit). A stated part larger than the
observed scatter therefore raises u_c above the fit's sigma. Errors common to every point are
propagated by refitting: the reference ePSF's registration shifts every centroid alike. Stage
translations do not move the image (sensitivity 0). Model selection (A): the models whose hold-out
RMS ties with the best one's (`ModelSelection.spread`) give other focal lengths and principal
points; the largest difference from the model used beyond what the noise explains (an estimate of
the bias between the models, ``sqrt(max(d**2 - |sigma_a**2 - sigma_b**2|, 0))``) is taken as a
standard uncertainty. Differences the noise explains add nothing: they are the fit's sigma again.
A camera model the operator states (``-p model=...``) is part of the measurand's definition: the
spread is then reported in the budget and counted as 0.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from procedures.budgets import budget_summary, equipment, temperature_contribution
from station.analysis import geometry
from station.analysis.camera_models import fit_camera_model
from station.analysis.uncertainty import Budget, Contribution, propagated

ARCSEC_RAD = math.pi / (180.0 * 3600.0)


def _map_sigma_px(fit, region: dict[str, list[float]], n: int = 9) -> np.ndarray:
    """1-sigma magnitude [n*n] (px) of the distortion displacement on an n x n grid over the
    validity region, from the covariance of the distortion coefficients (finite differences;
    the model-free corrections of the partition and spline models are not included: they are
    orthogonal to the parametric fields, and their error shows in the hold-out RMS)."""
    names = fit.distortion.names
    if not names:
        return np.zeros(n * n)
    gx, gy = np.meshgrid(np.linspace(*region["x"], n), np.linspace(*region["y"], n))
    pixels = np.column_stack([gx.ravel(), gy.ravel()])
    ideal = fit.undistort_mm(geometry.pixels_to_mm(pixels, fit.principal_point_px, fit.pitch_um))
    idx = [fit.param_names.index(k) for k in names]
    cov = fit.covariance[np.ix_(idx, idx)]
    base = fit.distortion.delta(ideal, fit.distortion_params)
    jac = np.empty((len(pixels), 2, len(names)))
    for k in range(len(names)):
        step = max(1e-6 * abs(fit.distortion_params[k]), 1e-3 * math.sqrt(cov[k, k]), 1e-30)
        params = fit.distortion_params.copy()
        params[k] += step
        jac[:, :, k] = (fit.distortion.delta(ideal, params) - base) / step / fit.pitch_mm
    var = np.einsum("nck,kl,ncl->nc", jac, cov, jac)
    return np.sqrt(np.clip(var, 0.0, None).sum(axis=1))


def _map_displacement_px(fit, region, n: int = 9) -> np.ndarray:
    gx, gy = np.meshgrid(np.linspace(*region["x"], n), np.linspace(*region["y"], n))
    pixels = np.column_stack([gx.ravel(), gy.ravel()])
    return pixels - fit.undistort(pixels)


def _quantities(fit, region) -> dict[str, tuple[str, float, float]]:
    """{quantity: (unit, value, fit sigma)} for the focal length, principal point, distortion
    map (RMS and maximum of the displacement magnitude over the validity region) and each
    distortion coefficient."""
    disp = np.hypot(*_map_displacement_px(fit, region).T)
    map_sigma = _map_sigma_px(fit, region)
    out = {
        "focal_mm": ("mm", fit.focal_mm, fit.focal_sigma_mm),
        "principal_point_x_px": (
            "px",
            float(fit.principal_point_px[0]),
            fit.param_sigma.get("cx_px", 0.0),
        ),
        "principal_point_y_px": (
            "px",
            float(fit.principal_point_px[1]),
            fit.param_sigma.get("cy_px", 0.0),
        ),
        "distortion_map_rms_px": (
            "px",
            float(np.sqrt(np.mean(disp**2))),
            float(np.sqrt(np.mean(map_sigma**2))),
        ),
        "distortion_map_max_px": ("px", float(disp.max()), float(map_sigma.max())),
    }
    for name in fit.distortion.names:
        out[f"coefficient_{name}"] = ("model unit", fit.params[name], fit.param_sigma[name])
    return out


def _common_shift_changes(fit, directions, pixels, fit_args, region, shift_px) -> dict[str, float]:
    """|change| of every quantity when every centroid moves by `shift_px` (2,), by refitting."""
    name, options, geometry_args = fit_args
    moved = fit_camera_model(
        name, directions, pixels + np.asarray(shift_px), **geometry_args, **options
    )
    before, after = _quantities(fit, region), _quantities(moved, region)
    changes = {k: abs(after[k][1] - before[k][1]) for k in before if k in after}
    d0 = _map_displacement_px(fit, region)
    d1 = _map_displacement_px(moved, region)
    dd = np.hypot(*(d1 - d0).T)
    changes["distortion_map_rms_px"] = float(np.sqrt(np.mean(dd**2)))
    changes["distortion_map_max_px"] = float(dd.max())
    return changes


_SPREAD_KEYS = {
    "focal_mm": ("focal_mm", None),
    "principal_point_x_px": ("principal_point_px", 0),
    "principal_point_y_px": ("principal_point_px", 1),
}


def _model_selection(spread: dict[str, Any], quantity: str) -> Contribution:
    """Model-selection contribution (module docstring) of `quantity` from `spread`."""
    key, k = _SPREAD_KEYS[quantity]
    d_max = float(spread[key] if k is None else spread[key][k])
    beyond = spread[f"{key}_beyond_noise"]
    u = float(beyond if k is None else beyond[k])
    others = [m for m in spread["models"] if m != spread["model"]]
    source = (
        f"models whose hold-out RMS ties ({', '.join(others)}): largest difference {d_max:.4g}, "
        f"beyond the noise {u:.4g} (the bias estimate, taken as a standard uncertainty)"
        if others
        else "no other model fits the hold-out equally well"
    )
    unit = "mm" if k is None else "px"
    if spread.get("model_stated"):
        source = (
            f"the camera model {spread['model']} was stated (-p model=...), not selected: "
            f"{source}; not counted"
        )
        return Contribution("model selection", "A", 0.0, source, 1.0, u, unit, stated=False)
    return Contribution("model selection", "A", u, source, 1.0, u, unit)


def reference_registration_px(reference) -> np.ndarray | None:
    """Standard uncertainty of the reference ePSF's registration.

    Parameters
    ----------
    reference : ReferenceEpsf
        The reference; its provenance holds the estimated and commanded grid offsets.

    Returns
    -------
    numpy.ndarray or None
        (x, y) px: the RMS of the estimated minus commanded grid offsets over sqrt(grid
        images); None if the offsets are not recorded.
    """
    prov = reference.provenance
    keys = ("dx_estimated_px", "dx_commanded_px", "dy_estimated_px", "dy_commanded_px")
    if not all(k in prov for k in keys):
        return None
    dx = np.asarray(prov["dx_estimated_px"]) - np.asarray(prov["dx_commanded_px"])
    dy = np.asarray(prov["dy_estimated_px"]) - np.asarray(prov["dy_commanded_px"])
    n = len(dx)
    return np.array([np.sqrt(np.mean(dx**2) / n), np.sqrt(np.mean(dy**2) / n)])


@dataclass(frozen=True)
class BenchSpecs:
    """The operator-side specifications the budgets use (type B, from the config's device
    sections, never `[sim.*]`; None: not stated) and the equipment (`procedures.budgets.equipment`).
    """

    stage_repeatability_urad: float | None
    stage_accuracy_um: float | None
    collimation_error_arcsec: float | None
    equipment: dict[str, Any]

    @classmethod
    def of(cls, config, header: dict[str, Any]) -> BenchSpecs:
        """The specifications of `config` and the device identities of the run `header`."""
        return cls(
            config.stage.repeatability_urad,
            config.stage.accuracy_um,
            config.collimator.collimation_error_arcsec,
            equipment(header, config),
        )


@dataclass(frozen=True)
class ModelUncertaintyInputs:
    """What the camera model's budgets are built from.

    `fit` is the chosen model fitted to the points (`directions` [n, 3] unit vectors, `pixels`
    [n, 2] px); `refit` = (model name, options, geometry args) refits it for the common shifts.
    `centroid_sigma_px` (None: not measured), `point_sigma_px` and `holdout_rms_px` are per
    coordinate, px; `region` the validity region ``{"x": [lo, hi], "y": [lo, hi]}`` px;
    `reference_sigma_px` the reference ePSF's registration (x, y) px (None: not recorded);
    `temps` the camera temperatures deg C (None: not recorded); `model_spread` the tied models'
    spread (`ModelSelection.spread`, None: no selection)."""

    fit: Any
    directions: np.ndarray
    pixels: np.ndarray
    refit: tuple[str, dict[str, Any], dict[str, Any]]
    specs: BenchSpecs
    centroid_sigma_px: float | None
    point_sigma_px: float
    holdout_rms_px: float | None
    region: dict[str, list[float]]
    reference_sigma_px: np.ndarray | None
    temps: np.ndarray | None
    model_spread: dict[str, Any] | None = None


def _per_point_parts(inputs: ModelUncertaintyInputs) -> list[Contribution]:
    """The parts of one point's scatter (px per coordinate): centroid noise, stage
    repeatability, collimation, and the model residual the others leave unexplained."""
    fit, specs = inputs.fit, inputs.specs
    scale_px_per_rad = fit.focal_mm / fit.pitch_mm
    dof = max(fit.residuals_px.size - len(fit.param_names), 1)
    point_sigma_px, holdout_rms_px = inputs.point_sigma_px, inputs.holdout_rms_px
    parts_px = [
        propagated(
            "centroid noise",
            "A",
            inputs.centroid_sigma_px,
            1.0,
            "px",
            "frame-to-frame scatter of each point's mean centroid (median standard error)",
        ),
        propagated(
            "stage repeatability",
            "B",
            specs.stage_repeatability_urad,
            scale_px_per_rad * 1e-6,
            "urad",
            "[stage] repeatability_urad: moves the star by f r / pitch",
        ),
        propagated(
            "collimation error",
            "B",
            specs.collimation_error_arcsec,
            scale_px_per_rad * ARCSEC_RAD,
            "arcsec",
            "[collimator] collimation_error_arcsec: acts like a stage angular error "
            "(taken independent between poses; a constant part is absorbed by the misalignment)",
        ),
    ]
    observed_px = max(point_sigma_px, holdout_rms_px or 0.0)
    explained2 = sum(c.standard_uncertainty**2 for c in parts_px)
    residual_px = math.sqrt(max(observed_px**2 - explained2, 0.0))
    parts_px.append(
        Contribution(
            "model residual",
            "A",
            residual_px,
            f"scatter about the model not explained above: max(in-sample {point_sigma_px:.4g}, "
            f"hold-out {holdout_rms_px or 0.0:.4g}) px per coordinate",
            1.0,
            residual_px,
            "px",
            float(dof),
        )
    )
    return parts_px


def _registration_lines(
    inputs: ModelUncertaintyInputs, common: dict[str, dict[str, float]] | None, quantity: str
) -> list[Contribution]:
    """The reference ePSF's registration, x and y: a shift common to every centroid."""
    lines = []
    for axis in ("x", "y"):
        if common is None:
            lines.append(
                propagated(
                    f"reference ePSF registration {axis}",
                    "A",
                    None,
                    0.0,
                    "px",
                    "the reference records no estimated grid offsets",
                )
            )
            continue
        k = 0 if axis == "x" else 1
        lines.append(
            propagated(
                f"reference ePSF registration {axis}",
                "A",
                float(inputs.reference_sigma_px[k]),
                common[axis].get(quantity, 0.0),
                "px",
                "RMS of estimated minus commanded grid offsets / sqrt(n): shifts every "
                "centroid alike (sensitivity by refitting)",
            )
        )
    return lines


def _quantity_lines(
    inputs: ModelUncertaintyInputs,
    parts_px: list[Contribution],
    common: dict[str, dict[str, float]] | None,
    quantity: str,
    sigma: float,
) -> tuple[Contribution, ...]:
    """The budget lines of one quantity whose fit sigma is `sigma` (module docstring)."""
    point_sigma_px = inputs.point_sigma_px
    c = sigma / point_sigma_px if point_sigma_px > 0 else 0.0
    lines = [
        dataclasses.replace(
            p,
            standard_uncertainty=c * p.standard_uncertainty,
            sensitivity=None if p.sensitivity is None else c * p.sensitivity,
        )
        for p in parts_px
    ]
    lines.append(
        propagated(
            "stage accuracy (linear)",
            "B",
            inputs.specs.stage_accuracy_um,
            0.0,
            "um",
            "[stage] accuracy_um: translations do not move the image of a collimated star",
        )
    )
    lines += _registration_lines(inputs, common, quantity)
    lines.append(temperature_contribution(inputs.temps))
    if inputs.model_spread is not None and quantity in _SPREAD_KEYS:
        lines.append(_model_selection(inputs.model_spread, quantity))
    return tuple(lines)


def camera_model_uncertainty(inputs: ModelUncertaintyInputs) -> dict[str, Any]:
    """Budgets of the camera model's results (module docstring).

    Parameters
    ----------
    inputs : ModelUncertaintyInputs
        The fit, its points and what the budgets are built from.

    Returns
    -------
    dict
        ``{"method", "budgets", "equipment", "warnings"}``: a budget (value, u_c, U, each
        contribution) per quantity in its unit: ``focal_mm`` (mm), ``principal_point_x_px``,
        ``principal_point_y_px``, ``distortion_map_rms_px``, ``distortion_map_max_px`` (px) and
        ``coefficient_<name>`` (model unit) per distortion coefficient.
    """
    fit, region = inputs.fit, inputs.region
    parts_px = _per_point_parts(inputs)
    common = None
    if inputs.reference_sigma_px is not None:
        common = {
            axis: _common_shift_changes(
                fit, inputs.directions, inputs.pixels, inputs.refit, region, shift
            )
            for axis, shift in (("x", (1.0, 0.0)), ("y", (0.0, 1.0)))
        }
    budgets = [
        Budget(quantity, unit, value, _quantity_lines(inputs, parts_px, common, quantity, sigma))
        for quantity, (unit, value, sigma) in _quantities(fit, region).items()
    ]
    method = (
        "GUM (JCGM 100): per-point parts propagated with c = sigma_fit / point_sigma_px; "
        "common shifts by refitting; root sum of squares; U = 2 u_c"
    )
    return budget_summary(budgets, inputs.specs.equipment, method)
