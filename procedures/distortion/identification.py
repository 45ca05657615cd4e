"""What a distortion run identifies (docs/results.md, "What is identified"): the frame of the
direction map, whether the principal point is separated from the mounting, whether f holds in
every gauge; and the rotation method's check of the joint fit."""

from __future__ import annotations

from typing import Any

import numpy as np

from station.analysis.camera_models import DEGENERATE_CORRELATION

FRAMES = {
    "sensor": "unit vectors in the sensor frame (eq. 1: +Z the optical axis); the mounting is "
    "identified (mounting prior), so the split into principal point and misalignment holds",
    "platform": "unit vectors in the platform (stage, nominal) frame: what stage and collimator "
    "determine, independent of the gauge; the sensor frame needs the mounting, which these data "
    "do not identify (give -p mounting_prior=... or [mounting])",
}


GAUGE_INVARIANT = (
    "direction_map: the pixel -> direction map (platform frame without a mounting prior)",
    "inter-star angles: the angle between the directions of any two pixels (He eq. 13)",
)


def focal_identification(principal_point_identified: bool) -> str:
    """Whether the focal length holds in every gauge, in words (issue: the gauge of the
    principal point and mounting moves f at second order, by 1.5 um at 10.8 stated sigma on a
    lens outside Brown with a 0.05 deg detector tilt)."""
    if principal_point_identified:
        return "the gauge is fixed (principal point identified), so f holds with it"
    return (
        "gauge-dependent: the principal point and the mounting are not separated, and in another "
        "gauge the focal length changes at second order in the gauge turn (on lenses outside "
        "Brown by more than its stated uncertainty); use f only with this principal point and "
        "misalignment, or give a mounting prior. The direction map and the angles between stars "
        "hold in every gauge"
    )


def principal_point_identification(fit, prior, prior_source: str) -> dict[str, Any]:
    """Whether the data separate the principal point from the mounting misalignment, and why.

    Parameters
    ----------
    fit : CameraModelFit
        The chosen model (its identifiability: the largest |correlation| principal point /
        misalignment).
    prior : MountingPrior or None
        The mounting prior, if any.
    prior_source : str
        Where the prior comes from (``-p mounting_prior``, ``[mounting]``).

    Returns
    -------
    dict
        ``identified`` (bool) and ``reason`` (text).
    """
    rho = fit.identifiability.get("pp_misalignment_max_abs_correlation")
    if prior is not None:
        return {
            "identified": True,
            "reason": f"separated from the mounting by the mounting prior ({prior_source}, "
            f"{prior.sigma_arcsec:g} arcsec per angle); |rho(pp, misalignment)| = {rho:.6f}",
        }
    if rho is None:
        return {
            "identified": True,
            "reason": "the misalignment is not fitted or the principal point is held fixed",
        }
    if rho > DEGENERATE_CORRELATION:
        return {
            "identified": False,
            "reason": f"the principal point and the mounting misalignment are correlated at "
            f"|rho| = {rho:.6f} (> {DEGENERATE_CORRELATION}): the star data separate them only "
            "through the perspective keystone, which thin-prism, tilt and decentring terms of a "
            "lens absorb, so the value depends on the camera model and the gauge. A mounting "
            "attitude measured on the sensor's alignment cube (-p mounting_prior=... or "
            "[mounting]) identifies it",
        }
    return {"identified": True, "reason": f"|rho(pp, misalignment)| = {rho:.6f}"}


def rotation_section(rotation, fit, pitch_um: float, circle_bias_px) -> dict[str, Any]:
    """Rotation-method keys. The roll centre is the image of the platform Z axis, which the joint
    fit also predicts (`roll_centre_predicted_px`): their difference checks the mount model. Its
    uncertainty holds the circle fit's statistical error and, as a type B contribution, the
    circle method's bias on this lens (`circle_bias_px`: the centre of circles fitted to the
    fitted model's own noise-free ring images minus its axis image; tilted rings and asymmetric
    distortion make it 0.03-0.15 px, docs/results.md). The principal point follows only with the
    misalignment, from the same joint fit, so its standard error includes the misalignment's
    (f / pitch times sigma(m_u, m_v)); it is not independent of the joint fit's principal point."""
    scale_px = fit.focal_mm / (pitch_um * 1e-3)
    m_sigma_px = scale_px * np.radians(fit.misalignment_sigma_deg[[1, 0]])
    predicted = fit.project_nominal(np.array([[0.0, 0.0, 1.0]]))[0]
    centre_u_px = np.hypot(rotation.roll_centre_sigma_px, circle_bias_px)
    return {
        "principal_point_rotation_px": rotation.principal_point_px.tolist(),
        "principal_point_rotation_sigma_px": np.hypot(centre_u_px, m_sigma_px).tolist(),
        "roll_centre_px": rotation.roll_centre_px.tolist(),
        "roll_centre_sigma_px": rotation.roll_centre_sigma_px.tolist(),
        "roll_centre_method_bias_px": np.asarray(circle_bias_px).tolist(),
        "roll_centre_uncertainty_px": centre_u_px.tolist(),
        "roll_centre_predicted_px": predicted.tolist(),
        "roll_centre_difference_px": (rotation.roll_centre_px - predicted).tolist(),
        "principal_point_difference_px": (
            rotation.principal_point_px - fit.principal_point_px
        ).tolist(),
    }
