"""The S-curve's default algorithm, chosen by evidence: the pupil model's fit to the reference
grid against the noise first, then the scan's own paired comparison of the S-curves."""

from __future__ import annotations

from typing import Any

import numpy as np

DEFAULT_ALGORITHM = "epsf_model"  # when its model reaches the noise on the reference grid
FALLBACK_ALGORITHM = "resampling"  # the model-free algorithm otherwise
EVIDENCE_SIGMA = 4.0  # standard errors by which the scan must favour another default


def default_choice(names: list[str], order) -> tuple[str, dict[str, Any]]:
    """The run's default algorithm and why: `DEFAULT_ALGORITHM` when its model reaches the noise
    on the reference grid, else `FALLBACK_ALGORITHM` (model-free) with a warning.

    Parameters
    ----------
    names : list of str
        The algorithms the run scores.
    order : OrderSelection or None
        The pupil model's order selection on the reference grid; None: epsf_model not fitted.

    Returns
    -------
    name : str
        The default algorithm.
    choice : dict
        The section's ``default_choice`` (``reason``, ``scores``, ``fallback``, ``warning``).
    """
    if order is None:
        name = DEFAULT_ALGORITHM if DEFAULT_ALGORITHM in names else names[0]
        return name, {"reason": "epsf_model not run: the first algorithm asked for"}
    scores = {"epsf_model_chi2_dof": order.chi2_dof, "dof": order.dof}
    if order.reached_noise:
        reason = (
            f"the pupil model fits the reference grid to the noise (chi2/dof "
            f"{order.chi2_dof:.3g}, {order.dof} dof)"
        )
        return DEFAULT_ALGORITHM, {"reason": reason, "scores": scores, "fallback": False}
    name = FALLBACK_ALGORITHM if FALLBACK_ALGORITHM in names else names[0]
    warning = (
        f"the pupil model cannot represent these data: chi2/dof {order.chi2_dof:.3g} at its "
        f"largest order ({order.dof} dof); the default is the model-free {name}, and "
        "epsf_model's figures are outside what its model represents"
    )
    return name, {"reason": warning, "scores": scores, "fallback": True, "warning": warning}


def scan_evidence(
    prior: str, choice: dict[str, Any], scurves_px: dict[str, np.ndarray]
) -> tuple[str, dict[str, Any]]:
    """The scan's own evidence on the default (key ``default_choice.scan_evidence``): another
    algorithm replaces ``prior`` (the choice by the reference fit) when its commanded-scored
    S-curve (``[n, 2]`` px per scan position, or per phase node; centred on its mean per axis,
    like the reported RMS) is significantly smaller: the mean over positions of
    ``e_prior^2 - e_other^2``, summed over x and y, above
    `EVIDENCE_SIGMA` standard errors. The comparison is paired on the same frames, so a move's
    stage error, common to both, enters only through the cross term. Of several, the one with
    the smallest S-curve."""
    centred = {n: _centred(e) for n, e in scurves_px.items()}
    base = centred[prior]
    mean_square = {n: float(np.nanmean(np.sum(e**2, axis=1))) for n, e in centred.items()}
    sigmas: dict[str, float] = {}
    for name, errors in centred.items():
        if name == prior:
            continue
        gain = base**2 - errors**2
        gain = gain[np.all(np.isfinite(gain), axis=1)]
        if len(gain) < 3:
            continue
        standard_error = float(np.sqrt(np.sum(gain.var(axis=0, ddof=1)) / len(gain)))
        total = float(gain.mean(axis=0).sum())
        sigmas[name] = total / standard_error if standard_error > 0 else 0.0
    better = [n for n, z in sigmas.items() if z > EVIDENCE_SIGMA]
    evidence = {
        "prior": prior,
        "mean_square_px2": mean_square,
        "gain_over_prior_sigma": sigmas,
        "threshold_sigma": EVIDENCE_SIGMA,
    }
    if not better:
        return prior, {**choice, "scan_evidence": evidence}
    name = min(better, key=lambda n: mean_square[n])
    reason = (
        f"the scan's own S-curve: {name} reads {np.sqrt(mean_square[name]):.4f} px RMS (x and y) "
        f"against {prior}'s {np.sqrt(mean_square[prior]):.4f} px, {sigmas[name]:.1f} standard "
        f"errors better; by the reference fit alone it was {prior} ({choice.get('reason')})"
    )
    chosen = {**choice, "reason": reason, "fallback": False, "scan_evidence": evidence}
    if "warning" in choice:
        scores = choice["scores"]
        chosen["warning"] = (
            f"the pupil model cannot represent these data: chi2/dof "
            f"{scores['epsf_model_chi2_dof']:.3g} at its largest order ({scores['dof']} dof); "
            f"the scan's own S-curve favours {name} by {sigmas[name]:.1f} standard errors, so "
            f"{name} is the default, but epsf_model's figures are outside what its model represents"
        )
    return name, chosen


def _centred(errors_px) -> np.ndarray:
    """Errors ``[n, 2]`` px about their mean per axis (finite rows), as `error_stats` reads
    them: the fitted offset is unknown, so only the deviations are the S-curve."""
    e = np.asarray(errors_px, float)
    return e - np.nanmean(e[np.all(np.isfinite(e), axis=1)], axis=0)
