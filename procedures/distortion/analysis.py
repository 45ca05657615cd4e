"""Analysis of a distortion run: centroids -> camera models -> focal length -> calibration.

Kept apart from the plan (`procedures.distortion`) because it is long. Reads only the run.
Writes `results.json["distortion"]`, `results/distortion.npz`, `results/distortion_lut.npz`
and `calibration.json` (docs/results.md).

Centroids of the `epsf_model` algorithm are chief-ray positions (`station.analysis.field_epsf`),
so a field-dependent coma that moves the spot's centroid does not enter the camera model. With
field references (`reference_field_points`) each point is centroided with the nearest reference,
or with the pupil model interpolated across the field (`FieldCentroiders`).

Standard errors of the camera model are scaled by the fit's residual variance: the residuals hold
the stage's pointing errors and the centroid's systematic errors, which the frame-to-frame
scatter (`centroid_sigma_px`) does not see.

What the run identifies comes first (docs/results.md, "What is identified"): the pixel ->
direction map, in the sensor frame when the mounting is known (a mounting prior) and otherwise
in the platform frame, which is gauge-free. The split into principal point + misalignment +
distortion follows with its identifiability; the principal point is marked not identified when
the data cannot separate it from the mounting.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from procedures.budgets import camera_model_uncertainty, reference_registration_px, temperatures_c
from procedures.centroiding import bench_optics
from procedures.progress import report_action
from procedures.reference_psf import load_reference, reference_from_steps
from station.analysis import geometry
from station.analysis.camera_models import (
    DEGENERATE_CORRELATION,
    MountingPrior,
    fit_camera_model,
    fit_selected_model,
    select_model,
)
from station.analysis.centroid import NoiseModel
from station.analysis.field_epsf import FieldCentroiders, field_h_of_pixels
from station.analysis.focal_estimators import ekf_focal, lms_focal
from station.analysis.linear_solve import require_small
from station.analysis.metrics import (
    angle_set_deviation,
    angular_distance_deviation_rad,
    out_of_fold_vectors,
    quest,
    quest_attitude_errors_rad,
)
from station.analysis.noise import estimate_noise_model
from station.analysis.principal_point import circle_method_bias_px, rotation_method
from station.analysis.tetra3_export import fit_tetra3_model
from station.analysis.windows import cut_windows
from station.config import load_config_text
from station.errors import AnalysisError, StationError
from station.files import atomic_write_text, to_jsonable
from station.runfile import Run, software_versions

DIRECTION_GRID_N = 33  # nodes per side of the pixel -> direction grid
MIN_READ_NOISE_ADU = 0.1  # temporal rms of a dark whose pixels barely change: no noise to measure


def _centroids(steps, centroider_for, window_px: int, saturation: float, field_h):
    """Mean centroid [n, 2] and its standard error [n, 2] per step (centroider
    `centroider_for(h)` at the step's field `field_h[k]`); NaN where none is valid."""
    means = np.full((len(steps), 2), np.nan)
    errors = np.full((len(steps), 2), np.nan)
    for k, step in enumerate(steps):
        try:
            windows, col0, row0 = cut_windows(step.frames, step.roi.col0, step.roi.row0, window_px)
        except StationError:
            continue
        result = centroider_for(field_h[k])(windows, col0, row0, saturation_adu=saturation)
        good = result.ok
        if good.sum() == 0:
            continue
        xy = np.column_stack([result.x_px[good], result.y_px[good]])
        means[k] = xy.mean(axis=0)
        if good.sum() > 1:
            errors[k] = xy.std(axis=0, ddof=1) / np.sqrt(good.sum())
    return means, errors


def _vectors_from_pixels(pixels, principal_point_px, focal_mm, pitch_um):
    mm = geometry.pixels_to_mm(pixels, np.asarray(principal_point_px), pitch_um)
    return geometry.ideal_mm_to_direction(mm, focal_mm)


def _references(proc, steps, config) -> list[tuple[np.ndarray, Any]]:
    """[(field h, ReferenceEpsf)]: the centre reference (this run's or `proc.reference.run`), then
    the field references of this run (steps tagged ``field_reference``)."""
    optics = bench_optics(config)
    sensor = config.sensor
    groups: dict[int, list] = {}
    for step in steps:
        if step.meta.get("role") in ("locate", "dark", "grid"):
            groups.setdefault(int(step.meta.get("field_reference", 0)), []).append(step)
    grid = proc.reference
    if grid.run:
        references = [(np.zeros(2), load_reference(Run.open(grid.run)))]
    else:
        reference, _ = reference_from_steps(
            groups.get(0, []), grid.window_px, optics, registration=grid.registration
        )
        references = [(np.zeros(2), reference)]
    # the field references are used only if asked for (a reanalysis may compare without them)
    extra = sorted(key for key in groups if 0 < key <= grid.field_points)
    for k in extra:
        star = groups[k][-1].meta["star_px"]
        reference, _ = reference_from_steps(
            groups[k], grid.window_px, optics, registration=grid.registration
        )
        h = field_h_of_pixels(star, sensor.width_px, sensor.height_px)[0]
        references.append((h, reference))
    return references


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
    pitch_um = geometry_args["pitch_um"]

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


def analyze_distortion(proc, run: Run) -> dict[str, Any]:
    config = load_config_text(run.config_text(), f"{run.path}/config.toml")
    sensor = config.sensor
    steps = list(run.steps())
    field = [s for s in steps if s.meta.get("role") == "field"]
    rolls = [s for s in steps if s.meta.get("role") == "roll"]
    if len(field) < 15:
        raise AnalysisError(f"{len(field)} field points: at least 15 are needed for a model")
    references = _references(proc, steps, config)
    dark = [s for s in steps if s.meta.get("role") == "dark" and not s.meta.get("field_reference")]
    noise, noise_source = _noise_model(proc, dark, field[:20])
    mode = proc.reference.field_mode
    library = FieldCentroiders(proc.algorithm, bench_optics(config), references, noise, mode)
    saturation = 2**sensor.bit_depth - 1

    def field_of(records):
        targets = [s.meta["target_px"] for s in records]
        return field_h_of_pixels(targets, sensor.width_px, sensor.height_px)

    report_action("centroiding the field points")
    pixels, pixel_errors = _centroids(field, library, proc.window_px, saturation, field_of(field))
    valid = np.all(np.isfinite(pixels), axis=1)
    if valid.sum() < 15:
        raise AnalysisError(f"only {valid.sum()} field points gave a centroid; check the run")
    poses = [s.pose_readback for s, ok in zip(field, valid, strict=True) if ok]
    pixels = pixels[valid]
    sigma_px = float(np.nanmedian(pixel_errors[valid])) if np.isfinite(pixel_errors).any() else None
    directions = geometry.star_directions_sensor(poses)
    prior, prior_source = _mounting_prior(proc, config)
    geometry_args = dict(
        pitch_um=sensor.pixel_pitch_um,
        width_px=sensor.width_px,
        height_px=sensor.height_px,
        focal_guess_mm=sensor.focal_length_mm,
        mounting_prior=prior,
    )

    report_action("fitting the camera models")
    selection = select_model(directions, pixels, **geometry_args)
    model_label = selection.best.label if proc.model == "auto" else proc.model
    chosen = next((s for s in selection.scores if s.label == model_label), None)
    name, options = (chosen.name, chosen.options) if chosen else (model_label, {})
    # Covariances scaled by the residual variance (see the module docstring).
    fit = fit_selected_model(selection, model_label, directions, pixels, **geometry_args)
    pinhole = fit_camera_model("pinhole", directions, pixels, **geometry_args)
    held_out = next((s.heldout_rms_px for s in selection.scores if s.label == model_label), None)
    for what, value in (("residual RMS", fit.rms_px), ("hold-out RMS", held_out)):
        if value is not None:
            require_small(
                f"the chosen camera model's ({model_label}) {what}",
                value,
                what="the model does not describe the measured points: check the points' "
                "identification (the distortion map) or choose another model",
            )
    spread = selection.spread(model_label) if chosen else None
    if spread is not None:
        spread["model_stated"] = proc.model != "auto"
    # the scatter the fit's standard errors are scaled by: with a model-free correction (spline,
    # partition) that of the parametric part, whose parameters the correction leaves alone
    dof = max(fit.residuals_px.size - len(fit.param_names), 1)
    point_sigma_px = float(np.sqrt(np.sum(fit.covariance_residuals_px**2) / dof))

    centre = geometry.array_centre_px(sensor.width_px, sensor.height_px)
    estimator_args = dict(
        pitch_um=sensor.pixel_pitch_um,
        principal_point_guess_px=tuple(centre),
        focal_guess_mm=sensor.focal_length_mm,
        max_pairs=20000,
    )
    corrected = fit.undistort(pixels)
    estimators = {}
    for label, points in (("raw", pixels), ("corrected", corrected)):
        for method, estimator in (("lms", lms_focal), ("ekf", ekf_focal)):
            estimate = estimator(points, directions, **estimator_args)
            estimators[f"{method}_{label}"] = {
                "focal_mm": estimate.focal_mm,
                "focal_sigma_mm": estimate.focal_sigma_mm,
                "principal_point_px": estimate.principal_point_px.tolist(),
                "converged": bool(estimate.converged),
                "pixel_sigma_px": estimate.pixel_sigma_px,
            }
    classic = estimators["lms_raw"]
    classic_vectors = _vectors_from_pixels(
        pixels, classic["principal_point_px"], classic["focal_mm"], sensor.pixel_pitch_um
    )
    calibrated_vectors = fit.inverse(pixels)
    # Angular distances are invariant to the (unknown) mounting rotation.
    deviation_classic = angular_distance_deviation_rad(classic_vectors, directions)
    deviation_calibrated = angular_distance_deviation_rad(calibrated_vectors, directions)
    quality = {
        label: _vector_set_quality(vectors, directions)
        for label, vectors in (("classic", classic_vectors), ("calibrated", calibrated_vectors))
    }
    holdout = _holdout_quality(directions, pixels, (name, options, geometry_args), estimator_args)

    rotation = None
    if rolls:
        roll_px, _ = _centroids(rolls, library, proc.window_px, saturation, field_of(rolls))
        roll_directions = geometry.star_directions_sensor([s.pose_readback for s in rolls])
        rings, ring_directions = [], []
        for ring in sorted({s.meta["ring"] for s in rolls}):
            members = [k for k, s in enumerate(rolls) if s.meta["ring"] == ring]
            members = [k for k in members if np.all(np.isfinite(roll_px[k]))]
            if len(members) >= 3:
                rings.append(roll_px[members])
                ring_directions.append(roll_directions[members])
        if rings:
            rotation = rotation_method(
                rings, tuple(fit.misalignment_deg), fit.focal_mm, sensor.pixel_pitch_um
            )
            circle_bias_px = circle_method_bias_px(fit.project_nominal, ring_directions)

    # The distortion map: measured points minus their ideal (undistorted) positions under the
    # selected model, i.e. the displacement eq. 8 describes (3 to 5 px at the he2011 corners).
    arrays = {
        "pixels_px": pixels,
        "displacement_px": pixels - corrected,
        "pinhole_displacement_px": pixels - pinhole.project_nominal(directions),
        f"residual_{model_label}": fit.residuals_px,
        "residual_pinhole": pinhole.residuals_px,
    }
    run.save_array("distortion", **arrays)
    grid = fit.lookup_grid(33)
    run.save_array("distortion_lut", **{k: np.asarray(v) for k, v in vars(grid).items()})
    identified = _principal_point_identification(fit, prior, prior_source)
    frame = "sensor" if identified["identified"] else "platform"
    run.save_array("direction_map", **_direction_grid(fit, frame, DIRECTION_GRID_N))

    section: dict[str, Any] = {
        "direction_map": {
            "frame": frame,
            "frame_meaning": _FRAMES[frame],
            "grid": "results/direction_map.npz",
            "grid_nodes_per_side": DIRECTION_GRID_N,
        },
        "principal_point_identified": identified["identified"],
        "principal_point_identification": identified["reason"],
        "focal_gauge_dependent": not identified["identified"],
        "focal_identification": _focal_identification(identified["identified"]),
        "gauge_invariant": list(GAUGE_INVARIANT),
        "identifiability": {"param_names": list(fit.param_names), **fit.identifiability},
        "model_selection_spread": spread,
        "mounting_prior": None if prior is None else {**prior.to_dict(), "source": prior_source},
        "model": model_label,
        "algorithm": proc.algorithm,
        "focal_mm": fit.focal_mm,
        "focal_sigma_mm": fit.focal_sigma_mm,
        "principal_point_px": fit.principal_point_px.tolist(),
        "principal_point_sigma_px": fit.principal_point_sigma_px.tolist(),
        "misalignment_deg": fit.misalignment_deg.tolist(),
        "residual_rms_px": fit.rms_px,
        "holdout_rms_px": held_out if chosen else None,
        "models": {
            s.label: {
                "holdout_rms_px": s.heldout_rms_px,
                "holdout_sigma_px": s.heldout_sigma_px,
                "residual_rms_px": s.train_rms_px,
                "n_params": s.n_params,
                "status": _model_status(s.fixed_parameters),
            }
            for s in selection.scores
        }
        | {label: {"status": f"dropped: {reason}"} for label, reason in selection.dropped.items()},
        "models_dropped": dict(selection.dropped),
        "model_selection": {**selection.tie, "model_stated": proc.model != "auto"},
        "fixed_parameters": dict(fit.fixed_parameters),
        "angular_distance_classic_rad": deviation_classic,
        "angular_distance_calibrated_rad": deviation_calibrated,
        "angle_set_deviation": {k: v["angle_set"] for k, v in quality.items()},
        "quest_attitude_scatter_rad": {k: v["quest_rms_rad"] for k, v in quality.items()},
        "angular_distance_pairs": "ordered (eq. 13 as printed)",
        "vector_metrics_points": "in-sample (the fitted points); *_holdout: 5-fold hold-out",
        **holdout,
        "estimators": estimators,
        "validity_region_px": {
            "x": [float(pixels[:, 0].min()), float(pixels[:, 0].max())],
            "y": [float(pixels[:, 1].min()), float(pixels[:, 1].max())],
        },
        "points": int(valid.sum()),
        "points_rejected": int((~valid).sum()),
        "centroid_sigma_px": sigma_px,
        "point_sigma_px": point_sigma_px,
        "references": library.summary(),
        "noise_model": {
            "read_noise_adu": noise.read_noise_adu,
            "gain_e_per_adu": noise.gain_e_per_adu,
            "bias_adu": noise.bias_adu,
            "source": noise_source,
        },
    }
    if rotation is not None:
        section.update(_rotation_section(rotation, fit, sensor.pixel_pitch_um, circle_bias_px))
    section["uncertainty"] = camera_model_uncertainty(
        fit, directions, pixels, (name, options, geometry_args), config, run.header,
        centroid_sigma_px=sigma_px, point_sigma_px=point_sigma_px,
        holdout_rms_px=section["holdout_rms_px"], region=section["validity_region_px"],
        reference_sigma_px=reference_registration_px(library.references[0]),
        temps=temperatures_c(field), model_spread=spread,
    )  # fmt: skip
    budgets = section["uncertainty"]["budgets"]
    section["focal_uncertainty_mm"] = budgets["focal_mm"]["combined_standard_uncertainty"]
    section["principal_point_uncertainty_px"] = [
        budgets[f"principal_point_{a}_px"]["combined_standard_uncertainty"] for a in "xy"
    ]
    section["direction_map"].update(
        holdout_rms_px=section["holdout_rms_px"],
        holdout_angle_rad=None
        if section["holdout_rms_px"] is None
        else section["holdout_rms_px"] * sensor.pixel_pitch_um * 1e-3 / fit.focal_mm,
        validity_region_px=section["validity_region_px"],
    )
    truth = run.header.get("truth")
    if truth and truth.get("mount") == "sensor":
        true_pp = np.array(truth["principal_point_px"])
        section["truth"] = {
            "focal_mm": truth["focal_mm"],
            "principal_point_px": truth["principal_point_px"],
            "mounting_misalignment_deg": truth["mounting_misalignment_deg"],
            "focal_error_um": (fit.focal_mm - truth["focal_mm"]) * 1e3,
            "focal_error_sigmas": (fit.focal_mm - truth["focal_mm"]) / fit.focal_sigma_mm,
            "principal_point_error_px": (fit.principal_point_px - true_pp).tolist(),
            "principal_point_error_sigmas": (
                (fit.principal_point_px - true_pp) / fit.principal_point_sigma_px
            ).tolist(),
            "principal_point_error_uncertainties": (
                (fit.principal_point_px - true_pp) / section["principal_point_uncertainty_px"]
            ).tolist(),
            "focal_error_uncertainties": (fit.focal_mm - truth["focal_mm"])
            / section["focal_uncertainty_mm"],
            "classic_focal_error_um": (classic["focal_mm"] - truth["focal_mm"]) * 1e3,
        }
    _write_calibration(run, config, fit, section)
    return section


def _noise_model(proc, dark, field) -> tuple[NoiseModel, dict[str, str]]:
    """Pixel noise (ADU) and where each term comes from: bias and read noise from the dark (never
    from lit frames), gain from the photon transfer of the field frames; `proc.read_noise_adu`
    and `proc.gain_e_per_adu` replace them where > 0. Refuses (`AnalysisError`) a run with no
    dark, and a dark with no temporal noise (noise-free data) unless both are stated."""
    frames = dark[-1].frames if dark else None
    if frames is None or len(frames) < 2:
        raise AnalysisError(
            "the run holds no dark of at least 2 frames, so the bias and the read noise cannot "
            "be estimated (they are not taken from lit frames); rerun with dark_frames >= 2."
        )
    noise = estimate_noise_model(frames, [s.frames for s in field])
    stated = proc.read_noise_adu > 0 and proc.gain_e_per_adu > 0
    if noise.read_noise_adu < MIN_READ_NOISE_ADU and not stated:
        raise AnalysisError(
            f"the dark shows no temporal noise (read noise {noise.read_noise_adu:.2g} ADU < "
            f"{MIN_READ_NOISE_ADU} ADU): noise-free frames have no noise model to estimate, and "
            "the centroid weights would be wrong. State it with -p read_noise_adu=... "
            "-p gain_e_per_adu=... (e.g. from an EMVA 1288 test)."
        )
    source = {
        "bias": "dark",
        "read_noise": "stated" if proc.read_noise_adu > 0 else "dark",
        "gain": "stated" if proc.gain_e_per_adu > 0 else "photon transfer of the field frames",
    }
    noise = NoiseModel(
        read_noise_adu=proc.read_noise_adu or noise.read_noise_adu,
        gain_e_per_adu=proc.gain_e_per_adu or noise.gain_e_per_adu,
        bias_adu=noise.bias_adu,
    )
    return noise, source


def _mounting_prior(proc, config) -> tuple[MountingPrior | None, str]:
    """The mounting prior and where it comes from: ``-p mounting_prior`` (first), the config's
    operator-side `[mounting]` section, or none."""
    text = str(getattr(proc, "mounting_prior", "") or "")
    if text:
        return MountingPrior.parse(text), "-p mounting_prior"
    if config.mounting is not None:
        m = config.mounting
        return MountingPrior(tuple(m.attitude_deg), m.uncertainty_arcsec), "[mounting]"
    return None, "none"


_FRAMES = {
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


def _focal_identification(principal_point_identified: bool) -> str:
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


def _principal_point_identification(fit, prior, prior_source: str) -> dict[str, Any]:
    """Whether the data separate the principal point from the mounting misalignment, and why."""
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


def _direction_grid(fit, frame: str, n: int) -> dict[str, np.ndarray]:
    """Pixel -> unit direction on an n x n grid of measured pixels over the whole array:
    ``directions[j, i]`` at ``(x_px[i], y_px[j])``, in `frame` (sensor or platform)."""
    xs = np.linspace(0.0, fit.width_px - 1.0, n)
    ys = np.linspace(0.0, fit.height_px - 1.0, n)
    gx, gy = np.meshgrid(xs, ys)
    d = fit.inverse(np.column_stack([gx.ravel(), gy.ravel()]), nominal=frame == "platform")
    return {"x_px": xs, "y_px": ys, "directions": d.reshape(n, n, 3)}


def _model_status(fixed_parameters: dict[str, str]) -> str:
    """Status in the models table: fitted, or fitted with the undetermined terms fixed."""
    return "fitted" + (f"; fixed: {', '.join(fixed_parameters)}" if fixed_parameters else "")


def _rotation_section(rotation, fit, pitch_um: float, circle_bias_px) -> dict[str, Any]:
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


def _tetra3rs_export(fit, region_px) -> dict[str, Any]:
    """The map as a tetra3rs CameraModel (`station.analysis.tetra3_export`, docs/results.md),
    fitted to the sensor-frame direction grid over the validity region."""
    grid = _direction_grid(fit, "sensor", DIRECTION_GRID_N)
    try:
        return fit_tetra3_model(
            grid["x_px"], grid["y_px"], grid["directions"], focal_px=fit.focal_mm / fit.pitch_mm,
            principal_point_px=fit.principal_point_px, width_px=fit.width_px,
            height_px=fit.height_px, region_px=region_px,
        ).to_dict()  # fmt: skip
    except StationError as error:
        return {"unavailable": str(error)}


def _write_calibration(run: Run, config, fit, section: dict[str, Any]) -> None:
    """calibration.json: the product a sensor team loads (docs/results.md), in this order: the
    pixel -> direction map (identified), then the parameter split with its identifiability."""
    lut_frame = (
        "sensor frame of the fitted split (ideal pixel = pinhole image with the fitted focal "
        "length and principal point); "
        + (
            "identified"
            if section["principal_point_identified"]
            else "not identified: use it only together with the fitted misalignment"
        )
    )
    calibration = {
        "direction_map": section["direction_map"],
        "parameter_split": {
            "principal_point_identified": section["principal_point_identified"],
            "principal_point_identification": section["principal_point_identification"],
            "focal_gauge_dependent": section["focal_gauge_dependent"],
            "focal_identification": section["focal_identification"],
            "gauge_invariant": section["gauge_invariant"],
            "identifiability": section["identifiability"],
            "model_selection_spread": section["model_selection_spread"],
            "model_selection": section["model_selection"],
            "mounting_prior": section["mounting_prior"],
            "focal_uncertainty_mm": section["focal_uncertainty_mm"],
            "principal_point_uncertainty_px": section["principal_point_uncertainty_px"],
        },
        "model": fit.to_dict(),
        "focal_mm": fit.focal_mm,
        "focal_sigma_mm": fit.focal_sigma_mm,
        "principal_point_px": fit.principal_point_px.tolist(),
        "principal_point_sigma_px": fit.principal_point_sigma_px.tolist(),
        "validity_region_px": section["validity_region_px"],
        "residual_rms_px": section["residual_rms_px"],
        "holdout_rms_px": section["holdout_rms_px"],
        "config_hash": config.hash(),
        "software": software_versions(),
        "lookup_grid": "results/distortion_lut.npz",
        "lookup_grid_frame": lut_frame,
        "uncertainty": section["uncertainty"],
    }
    try:
        camera_matrix, dist = fit.opencv()
        calibration["opencv"] = {
            "camera_matrix": camera_matrix.tolist(),
            "dist_coeffs": list(map(float, np.ravel(dist))),
            "frame": f"OpenCV camera frame (x right, y down, z the optical axis) of the "
            f"fitted split; {lut_frame.split('; ', 1)[1]}",
        }
    except StationError as error:
        calibration["opencv"] = {"unavailable": str(error)}
    calibration["tetra3rs"] = _tetra3rs_export(fit, section["validity_region_px"])
    text = json.dumps(calibration, indent=2, default=to_jsonable)  # in order: the map leads
    atomic_write_text(run.path / "calibration.json", text)
