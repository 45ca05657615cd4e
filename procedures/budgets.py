"""Uncertainty budgets of the calibration results (method: docs/results.md, "Uncertainty").

Built from the run alone: the data (type A), the operator-side specifications of the config's
device sections (type B; never `[sim.*]`), the device identities the engine recorded in the run
header (`bench`) and the calibration dates of the config. Budget arithmetic:
`station.analysis.uncertainty`.

The camera model's budgets (sensor mount) are `procedures.distortion.budget`; this module
holds the S-curve's and what both share (equipment, temperatures, the summary).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from station.analysis.uncertainty import (
    Budget,
    Contribution,
    budgets_dict,
    propagated,
)
from station.errors import AnalysisError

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


def temperature_contribution(temps: np.ndarray | None) -> Contribution:
    """The temperature line of a budget: recorded range (no coefficient stated) or not recorded."""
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


def budget_summary(budgets: list[Budget], equip: dict[str, Any], method: str) -> dict[str, Any]:
    """The ``uncertainty`` section: method, budgets, equipment and the warnings (once each)."""
    warnings = list(dict.fromkeys(w for b in budgets for w in b.warnings())) + equip["warnings"]
    return {
        "method": method,
        "budgets": budgets_dict(budgets),
        "equipment": equip,
        "warnings": warnings,
    }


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
        temperature_contribution(temps),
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


def _dark_line(spread_px: float | None, repeats: int | None) -> Contribution:
    """The random error's line for the noise of the run's own dark (type A, by a parametric
    bootstrap over `repeats` draws: `procedures.scurve.dark.dark_random_spread`); 0 where
    the run has none."""
    if spread_px is None or not repeats or not math.isfinite(spread_px):
        return Contribution(
            "the dark frames' noise", "A", 0.0, "not evaluated (fewer than 2 dark frames)"
        )
    return Contribution(
        "the dark frames' noise",
        "A",
        float(spread_px),
        f"the random error's spread over {repeats} re-centroidings of the scan, each with a "
        "fresh draw of the mean dark's residual (common to all frames of a position, so their "
        "scatter cannot show it)",
        dof=float(repeats - 1),
    )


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
            _dark_line(stats.get(f"random_dark_sd_{axis}_px"), stats.get("random_dark_repeats")),
            propagated(
                "intensity stability",
                "B",
                collimator.intensity_stability,
                random,
                "1",
                "[collimator] intensity_stability: the random error scales at most as 1 / flux",
            ),
            temperature_contribution(temps),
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
    out = budget_summary(
        first, equipment(header, config), "GUM (JCGM 100): root sum of squares; U = 2 u_c"
    )
    out.pop("budgets")
    out["algorithms"] = {name: budgets_dict(b) for name, b in per_algorithm.items()}
    return out
