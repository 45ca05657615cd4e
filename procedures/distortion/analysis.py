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

from dataclasses import dataclass
from typing import Any

import numpy as np

from procedures.budgets import temperatures_c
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
from station.analysis.windows import cut_windows
from station.config import load_config_text
from station.errors import AnalysisError, StationError
from station.runfile import Run

from .budget import (
    BenchSpecs,
    ModelUncertaintyInputs,
    camera_model_uncertainty,
    reference_registration_px,
)
from .calibration_file import DIRECTION_GRID_N, direction_grid, write_calibration
from .results import (
    AngleSet,
    DirectionMap,
    DistortionResults,
    Estimate,
    ModelScore,
    NoiseRecord,
    Region,
    Truth,
    Uncertainty,
)

MIN_READ_NOISE_ADU = 0.1  # temporal rms of a dark whose pixels barely change: no noise to measure
MIN_FIELD_POINTS = 15  # fewest field points a camera model is fitted to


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


@dataclass(frozen=True)
class DistortionInputs:
    """What the analysis takes from the run, read once (`analysis_inputs`); no step after it
    goes back to the config. Optics and sensor as the config states them (`[sensor]`); the
    stage and collimator specifications as the budgets use them (type B, never `[sim.*]`)."""

    proc: Any  # the Distortion procedure: its analysis parameters
    field: list  # StepRecords of role "field"
    rolls: list  # StepRecords of role "roll"
    library: FieldCentroiders  # the centroider of each field point
    noise: NoiseModel
    noise_source: dict[str, str]
    prior: MountingPrior | None
    prior_source: str
    pitch_um: float
    width_px: int
    height_px: int
    focal_guess_mm: float
    saturation_adu: float
    specs: BenchSpecs
    config_hash: str
    truth: dict[str, Any] | None  # the simulator's truth (sensor mount), None on a real bench

    @property
    def geometry_args(self) -> dict[str, Any]:
        """The sensor geometry and prior every camera-model fit takes."""
        return dict(
            pitch_um=self.pitch_um,
            width_px=self.width_px,
            height_px=self.height_px,
            focal_guess_mm=self.focal_guess_mm,
            mounting_prior=self.prior,
        )

    @property
    def estimator_args(self) -> dict[str, Any]:
        """The sensor geometry the classic LMS / EKF estimators take."""
        centre = geometry.array_centre_px(self.width_px, self.height_px)
        return dict(
            pitch_um=self.pitch_um,
            principal_point_guess_px=tuple(centre),
            focal_guess_mm=self.focal_guess_mm,
            max_pairs=20000,
        )

    def field_h(self, steps) -> np.ndarray:
        """Field position h [n, 2] of each step's target pixel."""
        targets = [s.meta["target_px"] for s in steps]
        return field_h_of_pixels(targets, self.width_px, self.height_px)

    def centroids(self, steps) -> tuple[np.ndarray, np.ndarray]:
        """Mean centroid and its standard error [n, 2] px of each step (`_centroids`)."""
        window_px = self.proc.window_px
        return _centroids(steps, self.library, window_px, self.saturation_adu, self.field_h(steps))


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


@dataclass(frozen=True)
class FieldPoints:
    """The field points that gave a centroid: pixels [n, 2] px, unit star directions [n, 3] in
    the platform frame (from the read-back poses), and the centroid noise."""

    pixels: np.ndarray
    directions: np.ndarray
    valid: np.ndarray  # [all field points] bool: gave a centroid
    centroid_sigma_px: float | None  # median standard error of a point's mean centroid


def measure_field(inputs: DistortionInputs) -> FieldPoints:
    """Centroid every field point; refuses (`AnalysisError`) fewer than 15 valid ones."""
    report_action("centroiding the field points")
    pixels, pixel_errors = inputs.centroids(inputs.field)
    valid = np.all(np.isfinite(pixels), axis=1)
    if valid.sum() < MIN_FIELD_POINTS:
        raise AnalysisError(f"only {valid.sum()} field points gave a centroid; check the run")
    poses = [s.pose_readback for s, ok in zip(inputs.field, valid, strict=True) if ok]
    sigma_px = float(np.nanmedian(pixel_errors[valid])) if np.isfinite(pixel_errors).any() else None
    return FieldPoints(pixels[valid], geometry.star_directions_sensor(poses), valid, sigma_px)


@dataclass(frozen=True)
class ModelFits:
    """The model selection and the chosen model's fit (covariances scaled by the residual
    variance, module docstring), with the pinhole fit beside it."""

    selection: Any  # ModelSelection
    label: str  # the chosen model's label
    chosen: Any  # its ModelScore, None if `label` is not among the candidates
    refit: tuple[str, dict[str, Any], dict[str, Any]]  # (name, options, geometry args)
    fit: Any  # CameraModelFit to all points
    pinhole: Any
    holdout_rms_px: float | None
    spread: dict[str, Any] | None  # ModelSelection.spread of the chosen model
    point_sigma_px: float  # the scatter the fit's standard errors are scaled by


def fit_models(inputs: DistortionInputs, points: FieldPoints) -> ModelFits:
    """Select and fit the camera model (`proc.model`, or the best hold-out for ``auto``)."""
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
    """He et al.'s LMS and EKF focal-length / principal-point estimators on the raw points and
    on the points corrected by the fitted distortion."""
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


def vector_metrics(
    inputs: DistortionInputs, points: FieldPoints, models: ModelFits, classic: Estimate
) -> dict[str, Any]:
    """Eq. 13, eq. 14 and the QUEST scatter of the classic and the calibrated vectors, in
    sample and on 5-fold hold-out (`_holdout_quality`); the results fields by name."""
    directions, pixels = points.directions, points.pixels
    classic_vectors = _vectors_from_pixels(
        pixels, classic.principal_point_px, classic.focal_mm, inputs.pitch_um
    )
    calibrated_vectors = models.fit.inverse(pixels)
    quality = {
        label: _vector_set_quality(vectors, directions)
        for label, vectors in (("classic", classic_vectors), ("calibrated", calibrated_vectors))
    }
    holdout = _holdout_quality(directions, pixels, models.refit, inputs.estimator_args)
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


def rotation_fields(inputs: DistortionInputs, fit) -> dict[str, Any]:
    """The rotation method on the roll circles (`_rotation_section`), {} without rolls."""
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
    return _rotation_section(rotation, fit, inputs.pitch_um, circle_bias_px)


def save_arrays(run: Run, points: FieldPoints, models: ModelFits, frame: str) -> None:
    """The distortion map, the residuals, the lookup grid and the direction map (npz).

    The distortion map: measured points minus their ideal (undistorted) positions under the
    selected model, i.e. the displacement eq. 8 describes (3 to 5 px at the he2011 corners)."""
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
    """The section's fields that the fit, the selection and the identification give."""
    fit, selection, prior, proc = models.fit, models.selection, inputs.prior, inputs.proc
    frame = "sensor" if identified["identified"] else "platform"
    noise = inputs.noise
    return DistortionResults(
        direction_map=DirectionMap(
            frame=frame,
            frame_meaning=_FRAMES[frame],
            grid="results/direction_map.npz",
            grid_nodes_per_side=DIRECTION_GRID_N,
        ),
        principal_point_identified=identified["identified"],
        principal_point_identification=identified["reason"],
        focal_gauge_dependent=not identified["identified"],
        focal_identification=_focal_identification(identified["identified"]),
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


def _vector_fields(results: DistortionResults, metrics: dict[str, Any]) -> None:
    """Set the eq. 13 / eq. 14 / QUEST fields of `results` from `vector_metrics`."""
    for key in ("angle_set_deviation", "angle_set_deviation_holdout"):
        metrics[key] = {k: AngleSet(**v) for k, v in metrics[key].items()}
    for key, value in metrics.items():
        setattr(results, key, value)


def uncertainty(
    inputs: DistortionInputs, points: FieldPoints, models: ModelFits, results: DistortionResults
) -> Uncertainty:
    """The camera model's budgets (`procedures.distortion.budget`)."""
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


def _stated_uncertainty(results: DistortionResults, fit, pitch_um: float) -> None:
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
    """The estimate's errors against the simulator's `truth` (sensor mount)."""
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
    metrics = vector_metrics(inputs, points, models, estimators["lms_raw"])
    rotation = rotation_fields(inputs, models.fit)
    identified = _principal_point_identification(models.fit, inputs.prior, inputs.prior_source)
    save_arrays(run, points, models, "sensor" if identified["identified"] else "platform")
    results = fit_results(inputs, points, models, identified)
    _vector_fields(results, metrics)
    results.estimators = estimators
    for key, value in rotation.items():
        setattr(results, key, value)
    results.uncertainty = uncertainty(inputs, points, models, results)
    _stated_uncertainty(results, models.fit, inputs.pitch_um)
    if inputs.truth is not None:
        results.truth = truth_scores(inputs.truth, models.fit, results, estimators["lms_raw"])
    write_calibration(run, inputs.config_hash, models.fit, results)
    return results.to_json()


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
