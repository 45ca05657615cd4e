"""Analysis of a distortion run: centroids -> camera models -> focal length -> calibration.

Reads only the run.
Writes `results.json["distortion"]` (`DistortionResults`), `results/distortion.npz`,
`results/distortion_lut.npz`, `results/direction_map.npz` and `calibration.json`
(docs/results.md).

The analysis flows one way: `analysis_inputs` reads the run once (config, steps, references,
noise model, mounting prior) into `DistortionInputs`; each step after it takes what the one
before it made: the field points (`measure_field`), the camera models (`fit_models`), the
classic estimators and the vector metrics, the rotation method, the budgets, the section.

Centroids of the `epsf_model` algorithm are chief-ray positions (`station.analysis.field_epsf`),
so a field-dependent coma that moves the spot's centroid does not enter the camera model. With
field references (`reference.field_points`) each point is centroided with the nearest reference,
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

from typing import Any

import numpy as np

from procedures.budgets import temperatures_c
from procedures.centroiding import bench_optics
from procedures.noise_rule import NoiseStatement, resolve_noise
from procedures.progress import report_action
from procedures.reference_psf import load_reference, reference_from_steps
from station.analysis import geometry
from station.analysis.camera_fit import fit_camera_model
from station.analysis.camera_prior import MountingPrior
from station.analysis.camera_selection import fit_selected_model, select_model
from station.analysis.centroid import NoiseModel
from station.analysis.field_epsf import FieldCentroiders, field_h_of_pixels
from station.analysis.focal_estimators import ekf_focal, lms_focal
from station.analysis.linear_solve import require_small
from station.analysis.principal_point import circle_method_bias_px, rotation_method
from station.config import load_config_text
from station.errors import AnalysisError
from station.runfile import Run

from .budget import (
    BenchSpecs,
    ModelUncertaintyInputs,
    camera_model_uncertainty,
    reference_registration_px,
)
from .calibration_file import DIRECTION_GRID_N, direction_grid, write_calibration
from .identification import (
    principal_point_identification,
    rotation_section,
)
from .inputs import DistortionInputs, FieldPoints, ModelFits
from .metrics import vector_metrics
from .results import (
    DistortionResults,
    Estimate,
    Uncertainty,
)
from .section import fit_results, set_stated_uncertainty, set_vector_fields, truth_scores

MIN_FIELD_POINTS = 15  # fewest field points a camera model is fitted to


def load_references(proc, steps, optics, width_px: int, height_px: int) -> list[tuple[Any, Any]]:
    """The reference ePSFs a distortion run's centroids use.

    Parameters
    ----------
    proc : Distortion
        The procedure (its `reference` group: `run`, `window_px`, `registration`,
        `field_points`).
    steps : list of StepRecord
        The run's steps; those of roles ``locate``, ``dark`` and ``grid`` are used.
    optics : PupilOptics
        The bench's optics as the config states them (`bench_optics`).
    width_px, height_px : int
        Array size, px.

    Returns
    -------
    list of (numpy.ndarray, ReferenceEpsf)
        (field h [2], reference): the centre reference (this run's or `proc.reference.run`'s),
        then the field references of this run (steps tagged ``field_reference``).
    """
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
        h = field_h_of_pixels(star, width_px, height_px)[0]
        references.append((h, reference))
    return references


def analysis_inputs(proc, run: Run) -> DistortionInputs:
    """Read what the analysis needs from `run`, once.

    Parameters
    ----------
    proc : Distortion
        The procedure with the run's (or the reanalysis's) parameters.
    run : Run
        The stored run.

    Returns
    -------
    DistortionInputs
        Steps by role, the centroiders, the noise model and the mounting prior with their
        sources, the sensor geometry, the bench specifications and the truth.
    """
    config = load_config_text(run.config_text(), f"{run.path}/config.toml")
    sensor = config.sensor
    steps = list(run.steps())
    field = [s for s in steps if s.meta.get("role") == "field"]
    rolls = [s for s in steps if s.meta.get("role") == "roll"]
    if len(field) < MIN_FIELD_POINTS:
        raise AnalysisError(f"{len(field)} field points: at least 15 are needed for a model")
    optics = bench_optics(config)
    references = load_references(proc, steps, optics, sensor.width_px, sensor.height_px)
    dark = [s for s in steps if s.meta.get("role") == "dark" and not s.meta.get("field_reference")]
    noise, noise_source = _noise_model(proc, dark, field[:20])
    mode = proc.reference.field_mode
    prior, prior_source = _mounting_prior(proc, config.mounting)
    truth = run.header.get("truth")
    return DistortionInputs(
        proc=proc,
        field=field,
        rolls=rolls,
        library=FieldCentroiders(proc.algorithm, optics, references, noise, mode),
        noise=noise,
        noise_source=noise_source,
        prior=prior,
        prior_source=prior_source,
        pitch_um=sensor.pixel_pitch_um,
        width_px=sensor.width_px,
        height_px=sensor.height_px,
        focal_guess_mm=sensor.focal_length_mm,
        saturation_adu=2**sensor.bit_depth - 1,
        specs=BenchSpecs.of(config, run.header),
        config_hash=config.hash(),
        truth=truth if truth and truth.get("mount") == "sensor" else None,
    )


def measure_field(inputs: DistortionInputs) -> FieldPoints:
    """Centroid every field point.

    Parameters
    ----------
    inputs : DistortionInputs
        The run's field steps and centroiders.

    Returns
    -------
    FieldPoints
        The points that gave a centroid: pixels [n, 2] px, star directions [n, 3] (platform
        frame), the mask over all field points, the median centroid standard error px.

    Raises
    ------
    AnalysisError
        Fewer than 15 points gave a centroid.
    """
    report_action("centroiding the field points")
    pixels, pixel_errors = inputs.centroids(inputs.field)
    valid = np.all(np.isfinite(pixels), axis=1)
    if valid.sum() < MIN_FIELD_POINTS:
        raise AnalysisError(f"only {valid.sum()} field points gave a centroid; check the run")
    poses = [s.pose_readback for s, ok in zip(inputs.field, valid, strict=True) if ok]
    sigma_px = float(np.nanmedian(pixel_errors[valid])) if np.isfinite(pixel_errors).any() else None
    return FieldPoints(pixels[valid], geometry.star_directions_sensor(poses), valid, sigma_px)


def fit_models(inputs: DistortionInputs, points: FieldPoints) -> ModelFits:
    """Select and fit the camera model (`proc.model`, or the best hold-out for ``auto``).

    Parameters
    ----------
    inputs : DistortionInputs
        The sensor geometry, the mounting prior and the procedure's `model`.
    points : FieldPoints
        The measured field points.

    Returns
    -------
    ModelFits
        The selection, the chosen model's fit to all points (covariances scaled by the residual
        variance), the pinhole fit, the hold-out RMS px, the tied models' spread and the point
        scatter px the standard errors are scaled by.

    Raises
    ------
    AnalysisError
        The chosen model's residual or hold-out RMS is too large to describe the points.
    """
    proc, geometry_args = inputs.proc, inputs.geometry_args
    directions, pixels = points.directions, points.pixels
    report_action("fitting the camera models")
    selection = select_model(directions, pixels, **geometry_args)
    label = selection.best.label if proc.model == "auto" else proc.model
    chosen = next((s for s in selection.scores if s.label == label), None)
    name, options = (chosen.name, chosen.options) if chosen else (label, {})
    fit = fit_selected_model(selection, label, directions, pixels, **geometry_args)
    pinhole = fit_camera_model("pinhole", directions, pixels, **geometry_args)
    held_out = next((s.heldout_rms_px for s in selection.scores if s.label == label), None)
    for what, value in (("residual RMS", fit.rms_px), ("hold-out RMS", held_out)):
        if value is not None:
            require_small(
                f"the chosen camera model's ({label}) {what}",
                value,
                what="the model does not describe the measured points: check the points' "
                "identification (the distortion map) or choose another model",
            )
    spread = selection.spread(label) if chosen else None
    if spread is not None:
        spread["model_stated"] = proc.model != "auto"
    # the scatter the fit's standard errors are scaled by: with a model-free correction (spline,
    # partition) that of the parametric part, whose parameters the correction leaves alone
    dof = max(fit.residuals_px.size - len(fit.param_names), 1)
    point_sigma_px = float(np.sqrt(np.sum(fit.covariance_residuals_px**2) / dof))
    holdout = held_out if chosen else None
    refit = (name, options, geometry_args)
    return ModelFits(selection, label, chosen, refit, fit, pinhole, holdout, spread, point_sigma_px)


def classic_estimators(inputs: DistortionInputs, points: FieldPoints, fit) -> dict[str, Estimate]:
    """He et al.'s LMS and EKF focal-length / principal-point estimators.

    Parameters
    ----------
    inputs : DistortionInputs
        The sensor geometry (`estimator_args`).
    points : FieldPoints
        The measured field points.
    fit : CameraModelFit
        The chosen model: its distortion corrects the points for the ``*_corrected`` estimates.

    Returns
    -------
    dict of str to Estimate
        ``lms_raw``, ``ekf_raw``, ``lms_corrected``, ``ekf_corrected``: focal length mm,
        principal point px, their sigmas, convergence.
    """
    corrected = fit.undistort(points.pixels)
    estimators = {}
    for label, pixels in (("raw", points.pixels), ("corrected", corrected)):
        for method, estimator in (("lms", lms_focal), ("ekf", ekf_focal)):
            estimate = estimator(pixels, points.directions, **inputs.estimator_args)
            estimators[f"{method}_{label}"] = Estimate(
                focal_mm=estimate.focal_mm,
                focal_sigma_mm=estimate.focal_sigma_mm,
                principal_point_px=estimate.principal_point_px.tolist(),
                converged=bool(estimate.converged),
                pixel_sigma_px=estimate.pixel_sigma_px,
            )
    return estimators


def rotation_fields(inputs: DistortionInputs, fit) -> dict[str, Any]:
    """The rotation method on the roll circles (`rotation_section`).

    Parameters
    ----------
    inputs : DistortionInputs
        The run's roll steps and centroiders.
    fit : CameraModelFit
        The chosen model (its misalignment and focal length; its own ring images for the
        circle method's bias).

    Returns
    -------
    dict
        The results fields of the rotation method by name (px); empty without rolls or without a
        ring of at least 3 centroided points.
    """
    rolls = inputs.rolls
    if not rolls:
        return {}
    roll_px, _ = inputs.centroids(rolls)
    roll_directions = geometry.star_directions_sensor([s.pose_readback for s in rolls])
    rings, ring_directions = [], []
    for ring in sorted({s.meta["ring"] for s in rolls}):
        members = [k for k, s in enumerate(rolls) if s.meta["ring"] == ring]
        members = [k for k in members if np.all(np.isfinite(roll_px[k]))]
        if len(members) >= 3:
            rings.append(roll_px[members])
            ring_directions.append(roll_directions[members])
    if not rings:
        return {}
    rotation = rotation_method(rings, tuple(fit.misalignment_deg), fit.focal_mm, inputs.pitch_um)
    circle_bias_px = circle_method_bias_px(fit.project_nominal, ring_directions)
    return rotation_section(rotation, fit, inputs.pitch_um, circle_bias_px)


def save_arrays(run: Run, points: FieldPoints, models: ModelFits, frame: str) -> None:
    """Save the distortion map, the residuals, the lookup grid and the direction map.

    The distortion map: measured points minus their ideal (undistorted) positions under the
    selected model, i.e. the displacement eq. 8 describes (3 to 5 px at the he2011 corners).

    Parameters
    ----------
    run : Run
        The run; ``results/distortion.npz``, ``distortion_lut.npz`` and ``direction_map.npz``
        are written into it.
    points : FieldPoints
        The measured field points.
    models : ModelFits
        The chosen model's and the pinhole fits.
    frame : str
        ``sensor`` or ``platform``: the frame of the direction map.
    """
    fit, pinhole, pixels = models.fit, models.pinhole, points.pixels
    arrays = {
        "pixels_px": pixels,
        "displacement_px": pixels - fit.undistort(pixels),
        "pinhole_displacement_px": pixels - pinhole.project_nominal(points.directions),
        f"residual_{models.label}": fit.residuals_px,
        "residual_pinhole": pinhole.residuals_px,
    }
    run.save_array("distortion", **arrays)
    grid = fit.lookup_grid(33)
    run.save_array("distortion_lut", **{k: np.asarray(v) for k, v in vars(grid).items()})
    run.save_array("direction_map", **direction_grid(fit, frame, DIRECTION_GRID_N))


def uncertainty(
    inputs: DistortionInputs, points: FieldPoints, models: ModelFits, results: DistortionResults
) -> Uncertainty:
    """The camera model's budgets (`procedures.distortion.budget`).

    Parameters
    ----------
    inputs : DistortionInputs
        The bench specifications, the reference and the field steps (temperatures).
    points : FieldPoints
        The measured field points.
    models : ModelFits
        The chosen model's fit, its refit arguments, spread and point scatter.
    results : DistortionResults
        The section so far (its hold-out RMS px and validity region px).

    Returns
    -------
    Uncertainty
        The budgets by quantity, the equipment, the warnings.
    """
    budget_inputs = ModelUncertaintyInputs(
        fit=models.fit,
        directions=points.directions,
        pixels=points.pixels,
        refit=models.refit,
        specs=inputs.specs,
        centroid_sigma_px=points.centroid_sigma_px,
        point_sigma_px=models.point_sigma_px,
        holdout_rms_px=results.holdout_rms_px,
        region=results.validity_region_px.to_json(),
        reference_sigma_px=reference_registration_px(inputs.library.references[0]),
        temps=temperatures_c(inputs.field),
        model_spread=models.spread,
    )
    return Uncertainty.from_json(camera_model_uncertainty(budget_inputs))


def analyze_distortion(proc, run: Run) -> dict[str, Any]:
    """The analysis of a distortion run (module docstring).

    Parameters
    ----------
    proc : Distortion
        The procedure with the run's (or the reanalysis's) parameters.
    run : Run
        The stored run; the arrays and ``calibration.json`` are written into it.

    Returns
    -------
    dict
        The ``distortion`` results section (`DistortionResults.to_json`).
    """
    inputs = analysis_inputs(proc, run)
    points = measure_field(inputs)
    models = fit_models(inputs, points)
    estimators = classic_estimators(inputs, points, models.fit)
    metrics = vector_metrics(
        points.directions,
        points.pixels,
        models.fit,
        models.refit,
        estimators["lms_raw"],
        inputs.estimator_args,
    )
    rotation = rotation_fields(inputs, models.fit)
    identified = principal_point_identification(models.fit, inputs.prior, inputs.prior_source)
    save_arrays(run, points, models, "sensor" if identified["identified"] else "platform")
    results = fit_results(inputs, points, models, identified)
    set_vector_fields(results, metrics)
    results.estimators = estimators
    for key, value in rotation.items():
        setattr(results, key, value)
    results.uncertainty = uncertainty(inputs, points, models, results)
    set_stated_uncertainty(results, models.fit, inputs.pitch_um)
    if inputs.truth is not None:
        results.truth = truth_scores(inputs.truth, models.fit, results, estimators["lms_raw"])
    write_calibration(run, inputs.config_hash, models.fit, results)
    return results.to_json()


def _noise_model(proc, dark, field) -> tuple[NoiseModel, dict[str, str]]:
    """Pixel noise (ADU) and where each term comes from, by the one noise rule
    (`procedures.noise_rule`): bias and read noise from the dark (never from lit frames), gain
    from the photon transfer of the field frames; `proc.read_noise_adu` and
    `proc.gain_e_per_adu` replace them where > 0. Refuses (`AnalysisError`) a run with no dark,
    and a dark with no temporal noise (noise-free data) unless both are stated."""
    frames = dark[-1].frames if dark else None
    if frames is None or len(frames) < 2:
        raise AnalysisError(
            "the run holds no dark of at least 2 frames, so the bias and the read noise cannot "
            "be estimated (they are not taken from lit frames); rerun with dark_frames >= 2."
        )
    statement = NoiseStatement(proc.read_noise_adu, proc.gain_e_per_adu)
    resolved = resolve_noise(statement, frames, [s.frames for s in field], "field frames")
    return resolved.require(), resolved.terms


def _mounting_prior(proc, mounting) -> tuple[MountingPrior | None, str]:
    """The mounting prior and where it comes from: ``-p mounting_prior`` (first), the config's
    operator-side `[mounting]` section (`mounting`, None if absent), or none."""
    text = str(getattr(proc, "mounting_prior", "") or "")
    if text:
        return MountingPrior.parse(text), "-p mounting_prior"
    if mounting is not None:
        prior = MountingPrior(tuple(mounting.attitude_deg), mounting.uncertainty_arcsec)
        return prior, "[mounting]"
    return None, "none"
