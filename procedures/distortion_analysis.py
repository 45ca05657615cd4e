"""Analysis of a distortion run: centroids -> camera models -> focal length -> calibration.

Kept apart from the plan (`procedures.distortion`) because it is long. Reads only the run.
Writes `results.json["distortion"]`, `results/distortion.npz`, `results/distortion_lut.npz`
and `calibration.json` (docs/results.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from procedures.centroiding import bench_centroider, bench_optics
from procedures.reference_psf import load_reference, reference_from_steps
from station.analysis import geometry
from station.analysis.camera_models import fit_camera_model, select_model
from station.analysis.focal_estimators import ekf_focal, lms_focal
from station.analysis.metrics import angular_distance_deviation_rad
from station.analysis.noise import estimate_noise_model
from station.analysis.principal_point import rotation_method
from station.analysis.windows import cut_windows
from station.config import load_config_text
from station.errors import AnalysisError, StationError
from station.runfile import Run, atomic_write_text, dumps, software_versions

MODEL_OPTIONS = {"polynomial": {"order": 3}}


def _centroids(steps, centroider, window_px: int, saturation: float):
    """Mean centroid [n, 2] and its standard error [n, 2] per step; NaN where none is valid."""
    means = np.full((len(steps), 2), np.nan)
    errors = np.full((len(steps), 2), np.nan)
    for k, step in enumerate(steps):
        try:
            windows, col0, row0 = cut_windows(step.frames, step.roi.col0, step.roi.row0, window_px)
        except StationError:
            continue
        result = centroider(windows, col0, row0, saturation_adu=saturation)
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


def analyze_distortion(proc, run: Run) -> dict[str, Any]:
    config = load_config_text(run.config_text(), f"{run.path}/config.toml")
    sensor = config.sensor
    steps = list(run.steps())
    field = [s for s in steps if s.meta.get("role") == "field"]
    rolls = [s for s in steps if s.meta.get("role") == "roll"]
    if len(field) < 15:
        raise AnalysisError(f"{len(field)} field points: at least 15 are needed for a model")
    if getattr(proc, "reference", ""):
        reference = load_reference(Run.open(proc.reference))
    else:
        reference, _ = reference_from_steps(steps, proc.reference_window_px, bench_optics(config))
    dark = [s for s in steps if s.meta.get("role") == "dark"]
    noise = estimate_noise_model(dark[-1].frames if dark else None, [s.frames for s in field[:20]])
    centroider = bench_centroider(proc.algorithm, config, reference, noise)
    saturation = 2**sensor.bit_depth - 1

    pixels, pixel_errors = _centroids(field, centroider, proc.window_px, saturation)
    valid = np.all(np.isfinite(pixels), axis=1)
    if valid.sum() < 15:
        raise AnalysisError(f"only {valid.sum()} field points gave a centroid; check the run")
    poses = [s.pose_readback for s, ok in zip(field, valid, strict=True) if ok]
    pixels = pixels[valid]
    sigma_px = float(np.nanmedian(pixel_errors[valid])) if np.isfinite(pixel_errors).any() else None
    directions = geometry.star_directions_sensor(poses)
    geometry_args = dict(
        pitch_um=sensor.pixel_pitch_um,
        width_px=sensor.width_px,
        height_px=sensor.height_px,
        focal_guess_mm=sensor.focal_length_mm,
    )

    selection = select_model(directions, pixels, **geometry_args)
    model_label = selection.best.label if proc.model == "auto" else proc.model
    chosen = next((s for s in selection.scores if s.label == model_label), None)
    name, options = (chosen.name, chosen.options) if chosen else (model_label, {})
    fit = fit_camera_model(
        name, directions, pixels, pixel_sigma_px=sigma_px, **geometry_args, **options
    )
    pinhole = fit_camera_model(
        "pinhole", directions, pixels, pixel_sigma_px=sigma_px, **geometry_args
    )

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
            }
    classic = estimators["lms_raw"]
    classic_vectors = _vectors_from_pixels(
        pixels, classic["principal_point_px"], classic["focal_mm"], sensor.pixel_pitch_um
    )
    calibrated_vectors = fit.inverse(pixels)
    # Angular distances are invariant to the (unknown) mounting rotation.
    deviation_classic = angular_distance_deviation_rad(classic_vectors, directions)
    deviation_calibrated = angular_distance_deviation_rad(calibrated_vectors, directions)

    rotation = None
    if rolls:
        roll_px, _ = _centroids(rolls, centroider, proc.window_px, saturation)
        rings = []
        for ring in sorted({s.meta["ring"] for s in rolls}):
            members = [k for k, s in enumerate(rolls) if s.meta["ring"] == ring]
            points = roll_px[members]
            points = points[np.all(np.isfinite(points), axis=1)]
            if len(points) >= 3:
                rings.append(points)
        if rings:
            rotation = rotation_method(
                rings, tuple(fit.misalignment_deg), fit.focal_mm, sensor.pixel_pitch_um
            )

    predicted_pinhole = pinhole.project_nominal(directions)
    arrays = {
        "pixels_px": pixels,
        "displacement_px": pixels - predicted_pinhole,
        f"residual_{model_label}": fit.residuals_px,
        "residual_pinhole": pinhole.residuals_px,
    }
    run.save_array("distortion", **arrays)
    grid = fit.lookup_grid(33)
    run.save_array("distortion_lut", **{k: np.asarray(v) for k, v in vars(grid).items()})

    section: dict[str, Any] = {
        "model": model_label,
        "algorithm": proc.algorithm,
        "focal_mm": fit.focal_mm,
        "focal_sigma_mm": fit.focal_sigma_mm,
        "principal_point_px": fit.principal_point_px.tolist(),
        "principal_point_sigma_px": fit.principal_point_sigma_px.tolist(),
        "misalignment_deg": fit.misalignment_deg.tolist(),
        "residual_rms_px": fit.rms_px,
        "holdout_rms_px": next(s.heldout_rms_px for s in selection.scores if s.label == model_label)
        if chosen
        else None,
        "models": {
            s.label: {
                "holdout_rms_px": s.heldout_rms_px,
                "residual_rms_px": s.train_rms_px,
                "n_params": s.n_params,
            }
            for s in selection.scores
        },
        "angular_distance_classic_rad": deviation_classic,
        "angular_distance_calibrated_rad": deviation_calibrated,
        "angular_distance_pairs": "ordered (eq. 13 as printed)",
        "estimators": estimators,
        "validity_region_px": {
            "x": [float(pixels[:, 0].min()), float(pixels[:, 0].max())],
            "y": [float(pixels[:, 1].min()), float(pixels[:, 1].max())],
        },
        "points": int(valid.sum()),
        "points_rejected": int((~valid).sum()),
        "centroid_sigma_px": sigma_px,
    }
    if rotation is not None:
        section["principal_point_rotation_px"] = rotation.principal_point_px.tolist()
        section["principal_point_rotation_sigma_px"] = rotation.roll_centre_sigma_px.tolist()
        section["roll_centre_px"] = rotation.roll_centre_px.tolist()
        section["principal_point_difference_px"] = (
            rotation.principal_point_px - fit.principal_point_px
        ).tolist()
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
            "classic_focal_error_um": (classic["focal_mm"] - truth["focal_mm"]) * 1e3,
        }
    _write_calibration(run, config, fit, section)
    return section


def _write_calibration(run: Run, config, fit, section: dict[str, Any]) -> None:
    """calibration.json: the product a sensor team loads (docs/results.md)."""
    calibration = {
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
    }
    try:
        camera_matrix, dist = fit.opencv()
        calibration["opencv"] = {
            "camera_matrix": camera_matrix.tolist(),
            "dist_coeffs": list(map(float, np.ravel(dist))),
        }
    except StationError as error:
        calibration["opencv"] = {"unavailable": str(error)}
    atomic_write_text(run.path / "calibration.json", dumps(calibration, indent=2))
