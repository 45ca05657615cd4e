"""The vector metrics of a distortion run (He et al. 2011 eq. 13, eq. 14, QUEST attitude
scatter): the classic pinhole vectors and the calibrated ones against the star directions, in
sample and on 5-fold hold-out."""

from __future__ import annotations

from typing import Any

import numpy as np

from station.analysis import geometry
from station.analysis.camera_fit import fit_camera_model
from station.analysis.focal_estimators import lms_focal
from station.analysis.metrics import (
    angle_set_deviation,
    angular_distance_deviation_rad,
    out_of_fold_vectors,
    quest,
    quest_attitude_errors_rad,
)

from .results import Estimate


def _vectors_from_pixels(pixels, principal_point_px, focal_mm, pitch_um):
    mm = geometry.pixels_to_mm(pixels, np.asarray(principal_point_px), pitch_um)
    return geometry.ideal_mm_to_direction(mm, focal_mm)


def _vector_set_quality(measured: np.ndarray, reference: np.ndarray) -> dict[str, Any]:
    """Eq. 14 (signed and absolute, pairs i < j) and the QUEST attitude scatter: the RMS angle
    between the attitude of each set of 10 consecutive points and that of all points (rad);
    an unmodelled distortion makes different parts of the field disagree on the attitude."""
    deviation = angle_set_deviation(measured, reference)
    _, overall = quest(measured, reference)
    errors = quest_attitude_errors_rad(measured, reference, 10, true_attitude=overall)
    return {
        "angle_set": {
            "signed": deviation.signed,
            "absolute": deviation.absolute,
            "pairs": deviation.n_pairs,
        },
        "quest_rms_rad": float(np.sqrt(np.mean(errors**2))),
    }


def _holdout_quality(directions, pixels, fit_args, estimator_args) -> dict[str, Any]:
    """Eq. 13, eq. 14 and the QUEST scatter on 5-fold hold-out vectors: each point's vector from
    the classic LMS or the camera model fitted without its fold, in the nominal stage frame (by
    the fitted misalignment, or for the classic model the QUEST attitude of its training
    points), so that vectors of different folds share one frame."""
    name, options, geometry_args = fit_args
    pitch_um = geometry_args["sensor"].pixel_pitch_um

    def classic(d, p):  # camera frame -> nominal frame by the training points' QUEST attitude
        e = lms_focal(p, d, **estimator_args)
        _, attitude = quest(_vectors_from_pixels(p, e.principal_point_px, e.focal_mm, pitch_um), d)
        return lambda q: (
            _vectors_from_pixels(q, e.principal_point_px, e.focal_mm, pitch_um) @ attitude
        )

    def calibrated(d, p):
        fit = fit_camera_model(name, d, p, **geometry_args, **options)
        return lambda q: fit.inverse(q, nominal=True)

    vectors = {
        "classic": out_of_fold_vectors(directions, pixels, classic),
        "calibrated": out_of_fold_vectors(directions, pixels, calibrated),
    }
    quality = {label: _vector_set_quality(v, directions) for label, v in vectors.items()}
    return {
        "angular_distance_holdout_rad": {
            label: angular_distance_deviation_rad(v, directions) for label, v in vectors.items()
        },
        "angle_set_deviation_holdout": {k: v["angle_set"] for k, v in quality.items()},
        "quest_attitude_scatter_holdout_rad": {k: v["quest_rms_rad"] for k, v in quality.items()},
    }


def vector_metrics(
    directions: np.ndarray,
    pixels: np.ndarray,
    fit,
    refit: tuple[str, dict[str, Any], dict[str, Any]],
    classic: Estimate,
    estimator_args: dict[str, Any],
) -> dict[str, Any]:
    """Eq. 13, eq. 14 and the QUEST scatter of the classic and the calibrated vectors.

    Parameters
    ----------
    directions : numpy.ndarray
        Unit star directions [n, 3], platform frame.
    pixels : numpy.ndarray
        Measured star pixels [n, 2], px.
    fit : CameraModelFit
        The chosen camera model fitted to all points.
    refit : tuple
        (model name, options, geometry args): refits it without each fold.
    classic : Estimate
        The LMS estimate on the raw points (the classic pinhole vectors).
    estimator_args : dict
        The LMS estimator's arguments (``sensor``: its SensorGeometry, ``max_pairs``).

    Returns
    -------
    dict
        The results fields by name: in sample and on 5-fold hold-out (`_holdout_quality`);
        angular distances in rad, QUEST scatter in rad.
    """
    pitch_um = estimator_args["sensor"].pixel_pitch_um
    classic_vectors = _vectors_from_pixels(
        pixels, classic.principal_point_px, classic.focal_mm, pitch_um
    )
    calibrated_vectors = fit.inverse(pixels)
    quality = {
        label: _vector_set_quality(vectors, directions)
        for label, vectors in (("classic", classic_vectors), ("calibrated", calibrated_vectors))
    }
    holdout = _holdout_quality(directions, pixels, refit, estimator_args)
    return {
        # Angular distances are invariant to the (unknown) mounting rotation.
        "angular_distance_classic_rad": angular_distance_deviation_rad(classic_vectors, directions),
        "angular_distance_calibrated_rad": angular_distance_deviation_rad(
            calibrated_vectors, directions
        ),
        "angle_set_deviation": {k: v["angle_set"] for k, v in quality.items()},
        "quest_attitude_scatter_rad": {k: v["quest_rms_rad"] for k, v in quality.items()},
        "angular_distance_pairs": "ordered (eq. 13 as printed)",
        "vector_metrics_points": "in-sample (the fitted points); *_holdout: 5-fold hold-out",
        "angular_distance_holdout_rad": holdout["angular_distance_holdout_rad"],
        "angle_set_deviation_holdout": holdout["angle_set_deviation_holdout"],
        "quest_attitude_scatter_holdout_rad": holdout["quest_attitude_scatter_holdout_rad"],
    }
