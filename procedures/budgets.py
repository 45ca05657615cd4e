"""Uncertainty budgets of the calibration results (method: docs/results.md, "Uncertainty").

Built from the run alone: the data (type A), the operator-side specifications of the config's
device sections (type B; never `[sim.*]`), the device identities the engine recorded in the run
header (`bench`) and the calibration dates of the config. Budget arithmetic:
`station.analysis.uncertainty`.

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
from typing import Any

import numpy as np

from station.analysis import geometry
from station.analysis.camera_fit import fit_camera_model
from station.analysis.uncertainty import (
    Budget,
    Contribution,
    budgets_dict,
    propagated,
)
from station.errors import AnalysisError

ARCSEC_RAD = math.pi / (180.0 * 3600.0)
DEVICES = ("stage", "collimator", "camera")


def equipment(header: dict[str, Any], config) -> dict[str, Any]:
    """Identity (as the devices reported it at run start, `run.json` ``bench``), serial number
    and calibration date (config) of the stage, collimator and camera."""
    bench = header.get("bench") or {}
    rows, warnings = [], []
    for name in DEVICES:
        section = getattr(config, name)
        date = section.calibration_date
        rows.append(
            {
                "device": name,
                "identity": str(bench.get(name, "not recorded")),
                "serial_number": section.serial_number or "not stated",
                "calibration_date": date or "not stated",
            }
        )
        if not date:
            warnings.append(
                f"{name}: no calibration date in the config ([{name}] calibration_date)"
            )
    return {"simulated": bool(bench.get("simulated", False)), "devices": rows, "warnings": warnings}


def temperatures_c(steps) -> np.ndarray | None:
    """Camera temperatures (deg C) recorded with the steps (`camera_meta["temperature_c"]`);
    None when no step recorded a finite one (a camera without a sensor reports NaN)."""
    values = [
        np.ravel(s.camera_meta["temperature_c"]) for s in steps if "temperature_c" in s.camera_meta
    ]
    temps = np.concatenate(values).astype(float) if values else np.empty(0)
    temps = temps[np.isfinite(temps)]
    return temps if temps.size else None


def _temperature(temps: np.ndarray | None) -> Contribution:
    if temps is None:
        return Contribution(
            "temperature",
            "A",
            0.0,
            "not recorded (the camera reported no temperature)",
            stated=False,
        )
    text = (
        f"recorded {temps.min():.2f} .. {temps.max():.2f} deg C ({len(temps)} readings); "
        "no thermal coefficient stated: its effect between steps is in the scatter above"
    )
    return Contribution("temperature", "A", 0.0, text)


def _finish(budgets: list[Budget], equip: dict[str, Any], method: str) -> dict[str, Any]:
    warnings = list(dict.fromkeys(w for b in budgets for w in b.warnings())) + equip["warnings"]
    return {
        "method": method,
        "budgets": budgets_dict(budgets),
        "equipment": equip,
        "warnings": warnings,
    }


# ---------------------------------------------------------------- camera model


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
    """Standard uncertainty (x, y) px of the reference ePSF's registration: the RMS of the
    estimated minus commanded grid offsets over sqrt(grid images); None if not recorded."""
    prov = reference.provenance
    keys = ("dx_estimated_px", "dx_commanded_px", "dy_estimated_px", "dy_commanded_px")
    if not all(k in prov for k in keys):
        return None
    dx = np.asarray(prov["dx_estimated_px"]) - np.asarray(prov["dx_commanded_px"])
    dy = np.asarray(prov["dy_estimated_px"]) - np.asarray(prov["dy_commanded_px"])
    n = len(dx)
    return np.array([np.sqrt(np.mean(dx**2) / n), np.sqrt(np.mean(dy**2) / n)])


def camera_model_uncertainty(
    fit,
    directions: np.ndarray,
    pixels: np.ndarray,
    fit_args: tuple[str, dict[str, Any], dict[str, Any]],
    config,
    header: dict[str, Any],
    *,
    centroid_sigma_px: float | None,
    point_sigma_px: float,
    holdout_rms_px: float | None,
    region: dict[str, list[float]],
    reference_sigma_px: np.ndarray | None,
    temps: np.ndarray | None,
    model_spread: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Budgets of the camera model's results (module docstring), the equipment and warnings."""
    scale_px_per_rad = fit.focal_mm / fit.pitch_mm
    stage, collimator = config.stage, config.collimator
    dof = max(fit.residuals_px.size - len(fit.param_names), 1)
    rep = stage.repeatability_urad
    col = collimator.collimation_error_arcsec
    parts_px = [
        propagated(
            "centroid noise",
            "A",
            centroid_sigma_px,
            1.0,
            "px",
            "frame-to-frame scatter of each point's mean centroid (median standard error)",
        ),
        propagated(
            "stage repeatability",
            "B",
            rep,
            scale_px_per_rad * 1e-6,
            "urad",
            "[stage] repeatability_urad: moves the star by f r / pitch",
        ),
        propagated(
            "collimation error",
            "B",
            col,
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
    common = None
    if reference_sigma_px is not None:
        common = {
            axis: _common_shift_changes(fit, directions, pixels, fit_args, region, shift)
            for axis, shift in (("x", (1.0, 0.0)), ("y", (0.0, 1.0)))
        }
    budgets = []
    for quantity, (unit, value, sigma) in _quantities(fit, region).items():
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
                stage.accuracy_um,
                0.0,
                "um",
                "[stage] accuracy_um: translations do not move the image of a collimated star",
            )
        )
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
                    float(reference_sigma_px[k]),
                    common[axis].get(quantity, 0.0),
                    "px",
                    "RMS of estimated minus commanded grid offsets / sqrt(n): shifts every "
                    "centroid alike (sensitivity by refitting)",
                )
            )
        lines.append(_temperature(temps))
        if model_spread is not None and quantity in _SPREAD_KEYS:
            lines.append(_model_selection(model_spread, quantity))
        budgets.append(Budget(quantity, unit, value, tuple(lines)))
    method = (
        "GUM (JCGM 100): per-point parts propagated with c = sigma_fit / point_sigma_px; "
        "common shifts by refitting; root sum of squares; U = 2 u_c"
    )
    return _finish(budgets, equipment(header, config), method)


# ---------------------------------------------------------------- S-curve


def _scan_nodes(stats: dict[str, Any], n_positions: int) -> tuple[int, float]:
    """(nodes, visits per node) of the S-curve's RMS: a phase scan's RMS is over its nodes,
    each the mean of its visits (nodes = visits - the visit scatter's degrees of freedom); a
    grid scan's over its positions, visited once each."""
    dof = (stats.get("scatter") or {}).get("visit_scatter_dof")
    if not dof:
        return n_positions, 1.0
    nodes = n_positions - int(dof)
    return nodes, n_positions / nodes


def _noisy_rms_uncertainty(rms: float, sigma: float, n: int) -> float:
    """Standard uncertainty of an RMS about the mean over `n` values, each carrying an
    independent error of standard deviation `sigma`, as an estimate of the error-free RMS: the
    upward bias ``rms - sqrt(rms^2 - (1 - 1/n) sigma^2)`` (exact in the squares: E[rms^2] =
    true^2 + (1 - 1/n) sigma^2; the whole rms where the errors explain all of it) and the scatter
    ``sigma / sqrt(n)`` in quadrature."""
    if n < 1:
        raise AnalysisError(f"need at least one value for an RMS, got {n}")
    bias = rms - math.sqrt(max(rms**2 - (1.0 - 1.0 / n) * sigma**2, 0.0))
    return float(math.hypot(bias, sigma / math.sqrt(n)))


def corrected_rms(rms: float, sigma: float, n: int) -> tuple[float, float]:
    """(value, standard uncertainty) of the error-free RMS from an RMS about the mean over `n`
    values, each carrying an independent error of standard deviation `sigma`: the bias removed in
    the squares, ``sqrt(max(rms^2 - (1 - 1/n) sigma^2, 0))``, and the scatter of rms^2,
    ``sqrt((4 value^2 sigma^2 + 2 sigma^4) / n)`` (normal errors), through d value = d rms^2 / (2
    value); at most `rms` (the true RMS lies between 0 and about the measured one)."""
    if n < 1:
        raise AnalysisError(f"need at least one value for an RMS, got {n}")
    value = math.sqrt(max(rms**2 - (1.0 - 1.0 / n) * sigma**2, 0.0))
    sd_square = math.sqrt((4 * value**2 * sigma**2 + 2 * sigma**4) / n)
    u = min(sd_square / (2 * value), rms) if value > 0 else rms
    return float(value), float(u)


def _systematic_lines(
    total: float,
    noise_node: float,
    stage_node: float,
    what: str,
    n_frames: int,
    visits: float,
    nodes: int,
    dof: int,
    config,
    temps: np.ndarray | None,
) -> tuple[Contribution, ...]:
    """The lines of a systematic-RMS budget whose combined uncertainty is `total`: the centroid
    noise and the stated stage accuracy (each node's error sd, px) share it in proportion to
    their variance, so the lines add up in quadrature to `total`; `what` names the share."""
    stage, collimator = config.stage, config.collimator
    sigma = math.hypot(noise_node, stage_node)
    share = total / sigma if sigma > 0 else 0.0  # u of each input: share * its sigma
    per_node = f"over {nodes} nodes" + (f" of {visits:g} visits" if visits > 1 else "")
    return (
        Contribution(
            "centroid noise",
            "A",
            share * noise_node,
            f"single-frame scatter / sqrt({n_frames} frames x {visits:g} visits) in each "
            f"node's mean, {per_node}: its share of {what}",
            None,
            noise_node,
            "px",
            float(dof),
        ),
        propagated(
            "stage accuracy",
            "B",
            stage.accuracy_um,
            share * stage_node / stage.accuracy_um if stage.accuracy_um else 0.0,
            "um",
            "[stage] accuracy_um: an independent error of each commanded displacement, "
            f"averaged over the {visits:g} visit(s) of a node, {per_node}: its share of {what}",
        ),
        propagated(
            "stage repeatability (angular)",
            "B",
            stage.repeatability_urad,
            0.0,
            "urad",
            "[stage] repeatability_urad: the scan uses translations only",
        ),
        propagated(
            "collimation error",
            "B",
            collimator.collimation_error_arcsec,
            0.0,
            "arcsec",
            "[collimator] collimation_error_arcsec: a constant spot shift, absorbed by the "
            "fitted offset",
        ),
        Contribution(
            "reference ePSF",
            "B",
            0.0,
            "part of the measurand: the algorithm is scored with this run's reference",
            sensitivity=0.0,
        ),
        _temperature(temps),
    )


def heavy_tailed(kurtosis: float | None, n_values: int) -> bool:
    """Whether a kurtosis measured on `n_values` deviations is above the normal 3 by more than 4
    of its standard errors under normality (sqrt(24 / n)): only then is it used."""
    return kurtosis is not None and kurtosis - 3.0 > 4.0 * math.sqrt(24.0 / max(n_values, 1))


def pooled_std_uncertainty(
    std: float, kurtosis: float | None, n_frames: int, n_positions: int
) -> float:
    """Standard uncertainty of a single-frame standard deviation pooled over `n_positions`
    groups of `n_frames` frames (deviations from each group's mean) whose errors need not be
    normal: ``Var(s^2) = sigma^4 ((kappa - 3) / f + 2 / (f - 1)) / n`` (kappa: the frame
    errors' kurtosis), so ``u(s) = s sqrt(...) / 2``. `kurtosis` is that of the deviations from
    the group means, whose excess is the errors' times ``((f - 1)^3 + 1) / (f^2 (f - 1))``; it
    counts where it is significantly heavy-tailed (`heavy_tailed`), else the errors are taken
    as normal: ``s / sqrt(2 n (f - 1))``."""
    f = float(n_frames)
    excess = 0.0
    if heavy_tailed(kurtosis, n_frames * n_positions):
        excess = (float(kurtosis) - 3.0) * f**2 * (f - 1) / ((f - 1) ** 3 + 1)
    return float(std * math.sqrt((excess / f + 2.0 / (f - 1)) / n_positions) / 2.0)


def _scurve_budgets(
    stats: dict[str, Any], n_positions: int, n_frames: int, config, temps: np.ndarray | None
) -> list[Budget]:
    """Budgets of one algorithm's S-curve systematic RMS and single-frame random error per axis
    (detector mount: stage translations move the spot by ``accuracy_um * scale / pitch_um`` px).

    The RMS is over the scan's nodes (`_scan_nodes`: m nodes of V visits; a grid scan: V = 1),
    and each node's mean carries the noise of V x frames frames and the mean of V independent
    stage errors: ``sigma^2 = (random^2 / frames + stage^2) / V``. That biases the reported RMS
    up and scatters it (`_noisy_rms_uncertainty`: the bias is counted as an uncertainty, so ±U
    about the reported RMS holds the error-free RMS more often than 95 % where the bias
    dominates). ``systematic_rms_corrected_*_px`` is the same RMS with that bias removed
    (`corrected_rms`), whose uncertainty is its scatter alone (docs/study.md)."""
    pitch_um = config.sensor.pixel_pitch_um
    stage, collimator = config.stage, config.collimator
    dof = n_positions * (n_frames - 1)
    nodes, visits = _scan_nodes(stats, n_positions)
    scan = (n_frames, visits, nodes, dof, config, temps)
    budgets = []
    corrected = []
    for axis in ("x", "y"):
        rms, random = stats[f"rms_{axis}_px"], stats[f"random_{axis}_px"]
        noise_node = random / math.sqrt(n_frames * visits) if math.isfinite(random) else 0.0
        stage_node = 0.0
        if stage.accuracy_um:
            stage_node = stage.accuracy_um * (stage.axes.scale or 1.0) / pitch_um
            stage_node /= math.sqrt(visits)
        sigma = math.hypot(noise_node, stage_node)
        total = _noisy_rms_uncertainty(rms, sigma, nodes) if sigma > 0 else 0.0
        lines = _systematic_lines(
            total, noise_node, stage_node, "the RMS's bias and scatter", *scan
        )
        budgets.append(Budget(f"systematic_rms_{axis}_px", "px", rms, lines))
        value, u = corrected_rms(rms, sigma, nodes) if sigma > 0 else (rms, 0.0)
        lines = _systematic_lines(u, noise_node, stage_node, "the corrected RMS's scatter", *scan)
        corrected.append(Budget(f"systematic_rms_corrected_{axis}_px", "px", value, lines))
        if not math.isfinite(random):
            continue
        kurtosis = stats.get(f"random_kurtosis_{axis}")
        lines = (
            Contribution(
                "sampling of the scatter",
                "A",
                pooled_std_uncertainty(random, kurtosis, n_frames, n_positions),
                f"pooled single-frame standard deviation, {dof} degrees of freedom; "
                + (
                    f"the frames' deviations have kurtosis {kurtosis:.2f} (normal 3): heavier "
                    "tails spread a standard deviation more"
                    if heavy_tailed(kurtosis, n_frames * n_positions)
                    else "frame errors normal (kurtosis consistent with 3 or not recorded)"
                ),
                dof=float(dof),
            ),
            propagated(
                "intensity stability",
                "B",
                collimator.intensity_stability,
                random,
                "1",
                "[collimator] intensity_stability: the random error scales at most as 1 / flux",
            ),
            _temperature(temps),
        )
        budgets.append(Budget(f"random_{axis}_px", "px", random, lines))
    return budgets + corrected


def scurve_uncertainty(
    algorithms: dict[str, dict[str, Any]],
    n_positions: int,
    n_frames: int,
    config,
    header: dict[str, Any],
    temps: np.ndarray | None,
) -> dict[str, Any]:
    """Budgets of every algorithm's S-curve figures (``algorithms.<name>``), the equipment and
    the warnings (once, not per algorithm)."""
    per_algorithm = {
        name: _scurve_budgets(stats, n_positions, n_frames, config, temps)
        for name, stats in algorithms.items()
    }
    first = next(iter(per_algorithm.values()), [])
    out = _finish(
        first, equipment(header, config), "GUM (JCGM 100): root sum of squares; U = 2 u_c"
    )
    out.pop("budgets")
    out["algorithms"] = {name: budgets_dict(b) for name, b in per_algorithm.items()}
    return out
