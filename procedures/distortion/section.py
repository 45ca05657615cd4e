"""The distortion results section assembled from the analysis's steps (`analysis`): the fit,
the selection and the identification first, then the vector metrics, the stated uncertainty
and the scores against the simulator's truth."""

from __future__ import annotations

from typing import Any

import numpy as np

from .calibration_file import DIRECTION_GRID_N
from .identification import FRAMES, GAUGE_INVARIANT, focal_identification
from .inputs import DistortionInputs, FieldPoints, ModelFits
from .results import (
    AngleSet,
    DirectionMap,
    DistortionResults,
    Estimate,
    ModelScore,
    NoiseRecord,
    Region,
    Truth,
)


def _model_status(fixed_parameters: dict[str, str]) -> str:
    """Status in the models table: fitted, or fitted with the undetermined terms fixed."""
    return "fitted" + (f"; fixed: {', '.join(fixed_parameters)}" if fixed_parameters else "")


def _model_table(selection) -> dict[str, ModelScore]:
    """Every candidate's scores, and the dropped ones with why."""
    return {
        s.label: ModelScore(
            holdout_rms_px=s.heldout_rms_px,
            holdout_sigma_px=s.heldout_sigma_px,
            residual_rms_px=s.train_rms_px,
            n_params=s.n_params,
            status=_model_status(s.fixed_parameters),
        )
        for s in selection.scores
    } | {label: ModelScore(status=f"dropped: {why}") for label, why in selection.dropped.items()}


def _region(pixels: np.ndarray) -> Region:
    """The measured field (the map's validity region), px."""
    return Region(
        x_px=[float(pixels[:, 0].min()), float(pixels[:, 0].max())],
        y_px=[float(pixels[:, 1].min()), float(pixels[:, 1].max())],
    )


def fit_results(
    inputs: DistortionInputs, points: FieldPoints, models: ModelFits, identified: dict[str, Any]
) -> DistortionResults:
    """The section's fields that the fit, the selection and the identification give.

    Parameters
    ----------
    inputs : DistortionInputs
        The procedure, the noise model and the mounting prior with their sources, the references.
    points : FieldPoints
        The measured field points.
    models : ModelFits
        The selection and the chosen model's fit.
    identified : dict
        `principal_point_identification`'s answer.

    Returns
    -------
    DistortionResults
        The section without the vector metrics, the estimators, the rotation method, the budgets
        and the truth (set by the analysis's later steps).
    """
    fit, selection, prior, proc = models.fit, models.selection, inputs.prior, inputs.proc
    frame = "sensor" if identified["identified"] else "platform"
    noise = inputs.noise
    return DistortionResults(
        direction_map=DirectionMap(
            frame=frame,
            frame_meaning=FRAMES[frame],
            grid="results/direction_map.npz",
            grid_nodes_per_side=DIRECTION_GRID_N,
        ),
        principal_point_identified=identified["identified"],
        principal_point_identification=identified["reason"],
        focal_gauge_dependent=not identified["identified"],
        focal_identification=focal_identification(identified["identified"]),
        gauge_invariant=list(GAUGE_INVARIANT),
        identifiability={"param_names": list(fit.param_names), **fit.identifiability},
        model_selection_spread=models.spread,
        mounting_prior=None
        if prior is None
        else {**prior.to_dict(), "source": inputs.prior_source},
        model=models.label,
        algorithm=proc.algorithm,
        focal_mm=fit.focal_mm,
        focal_sigma_mm=fit.focal_sigma_mm,
        principal_point_px=fit.principal_point_px.tolist(),
        principal_point_sigma_px=fit.principal_point_sigma_px.tolist(),
        misalignment_deg=fit.misalignment_deg.tolist(),
        residual_rms_px=fit.rms_px,
        holdout_rms_px=models.holdout_rms_px,
        models=_model_table(selection),
        models_dropped=dict(selection.dropped),
        model_selection={**selection.tie, "model_stated": proc.model != "auto"},
        fixed_parameters=dict(fit.fixed_parameters),
        validity_region_px=_region(points.pixels),
        points=int(points.valid.sum()),
        points_rejected=int((~points.valid).sum()),
        centroid_sigma_px=points.centroid_sigma_px,
        point_sigma_px=models.point_sigma_px,
        references=inputs.library.summary(),
        noise_model=NoiseRecord(
            read_noise_adu=noise.read_noise_adu,
            gain_e_per_adu=noise.gain_e_per_adu,
            bias_adu=noise.bias_adu,
            source=inputs.noise_source,
        ),
    )


def set_vector_fields(results: DistortionResults, metrics: dict[str, Any]) -> None:
    """Set the eq. 13 / eq. 14 / QUEST fields of `results` from `vector_metrics`."""
    for key in ("angle_set_deviation", "angle_set_deviation_holdout"):
        metrics[key] = {k: AngleSet(**v) for k, v in metrics[key].items()}
    for key, value in metrics.items():
        setattr(results, key, value)


def set_stated_uncertainty(results: DistortionResults, fit, pitch_um: float) -> None:
    """u_c of f and the principal point from the budgets; the map's hold-out and region."""
    budgets = results.uncertainty
    results.focal_uncertainty_mm = budgets.combined_u("focal_mm")
    results.principal_point_uncertainty_px = [
        budgets.combined_u(f"principal_point_{a}_px") for a in "xy"
    ]
    dmap, holdout = results.direction_map, results.holdout_rms_px
    dmap.holdout_rms_px = holdout
    dmap.holdout_angle_rad = None if holdout is None else holdout * pitch_um * 1e-3 / fit.focal_mm
    dmap.validity_region_px = results.validity_region_px


def truth_scores(truth: dict[str, Any], fit, results: DistortionResults, classic: Estimate):
    """The estimate's errors against the simulator's truth (sensor mount).

    Parameters
    ----------
    truth : dict
        The truth the simulated bench recorded in the run header.
    fit : CameraModelFit
        The chosen model.
    results : DistortionResults
        The section with its stated uncertainties (u_c of f mm and of the principal point px).
    classic : Estimate
        The LMS estimate on the raw points.

    Returns
    -------
    Truth
        Errors in um (focal length) and px (principal point), and in units of the fit's sigma
        and of the stated u_c.
    """
    true_pp = np.array(truth["principal_point_px"])
    return Truth(
        focal_mm=truth["focal_mm"],
        principal_point_px=truth["principal_point_px"],
        mounting_misalignment_deg=truth["mounting_misalignment_deg"],
        focal_error_um=(fit.focal_mm - truth["focal_mm"]) * 1e3,
        focal_error_sigmas=(fit.focal_mm - truth["focal_mm"]) / fit.focal_sigma_mm,
        principal_point_error_px=(fit.principal_point_px - true_pp).tolist(),
        principal_point_error_sigmas=(
            (fit.principal_point_px - true_pp) / fit.principal_point_sigma_px
        ).tolist(),
        principal_point_error_uncertainties=(
            (fit.principal_point_px - true_pp) / results.principal_point_uncertainty_px
        ).tolist(),
        focal_error_uncertainties=(fit.focal_mm - truth["focal_mm"]) / results.focal_uncertainty_mm,
        classic_focal_error_um=(classic.focal_mm - truth["focal_mm"]) * 1e3,
    )
