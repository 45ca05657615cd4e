"""The values the distortion analysis's steps hand down (`analysis`): the inputs read once from
the run, the measured field points, the fitted camera models."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from station.analysis.camera_models import SensorGeometry
from station.analysis.camera_prior import MountingPrior
from station.analysis.centroid import NoiseModel
from station.analysis.field_epsf import FieldCentroiders, field_h_of_pixels
from station.analysis.windows import cut_windows
from station.errors import StationError

from .budget import BenchSpecs


def centroids(steps, centroider_for, window_px: int, saturation: float, field_h):
    """Mean centroid and its standard error per step.

    Parameters
    ----------
    steps : list of StepRecord
        The steps (frames and readout window).
    centroider_for : callable
        ``centroider_for(h)``: the centroider at field position h.
    window_px : int
        Centroid window size, px.
    saturation : float
        Saturation level, ADU.
    field_h : numpy.ndarray
        Field position [n, 2] of each step.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        Mean centroid [n, 2] px and its standard error [n, 2] px; NaN where no frame gave a
        valid centroid (the standard error also where only one did).
    """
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
    def sensor(self) -> SensorGeometry:
        """The sensor as the config states it; its focal length is the fits' start."""
        return SensorGeometry(self.pitch_um, self.width_px, self.height_px, self.focal_guess_mm)

    @property
    def geometry_args(self) -> dict[str, Any]:
        """The sensor geometry and prior every camera-model fit takes."""
        return dict(sensor=self.sensor, mounting_prior=self.prior)

    @property
    def estimator_args(self) -> dict[str, Any]:
        """What the classic LMS / EKF estimators take: the sensor geometry (they start at the
        array centre and its nominal focal length) and the number of star pairs."""
        return dict(sensor=self.sensor, max_pairs=20000)

    def field_h(self, steps) -> np.ndarray:
        """Field position h [n, 2] of each step's target pixel."""
        targets = [s.meta["target_px"] for s in steps]
        return field_h_of_pixels(targets, self.width_px, self.height_px)

    def centroids(self, steps) -> tuple[np.ndarray, np.ndarray]:
        """Mean centroid and its standard error [n, 2] px of each step (`centroids`)."""
        window_px = self.proc.window_px
        return centroids(steps, self.library, window_px, self.saturation_adu, self.field_h(steps))


@dataclass(frozen=True)
class FieldPoints:
    """The field points that gave a centroid: pixels [n, 2] px, unit star directions [n, 3] in
    the platform frame (from the read-back poses), and the centroid noise."""

    pixels: np.ndarray
    directions: np.ndarray
    valid: np.ndarray  # [all field points] bool: gave a centroid
    centroid_sigma_px: float | None  # median standard error of a point's mean centroid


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
