"""Focal length on a lens of the f-theta kind with a mounting prior (issue 11, part 5): the
noise-free true pixels of configs/sim-lens-ftheta.toml on the reduced 7 x 7 plan, fitted with the
true mounting as prior. The f-theta mapping has a fifth-order radial term (0.09 px at the
corner) that the 2-D polynomial of order 3 lacks; fitted without it, it goes into the focal
length (-0.55 um, 2.7 times the focal length's noise sigma of the reduced plan). The radial field
``(x, y) r^4`` of `polynomial3r5` takes it. Noise-free, so the bounds are deterministic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from procedures.distortion.plan import field_points
from sim_backend.geometry import CameraTruth, DistortionSpec, lens_spec, project
from station.analysis import geometry
from station.analysis.camera_models import (
    DEFAULT_CANDIDATES,
    MountingPrior,
    fit_camera_model,
    select_model,
)
from station.analysis.distortion_models import PolynomialDistortion
from station.config import load_config
from station.errors import AnalysisError

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim-lens-ftheta.toml"
# the focal length's fit sigma on the reduced plan at SNR ~100 is 0.2 to 0.4 um
# (docs/results.md): a truncation bias must stay far below it
MAX_BIAS_UM = 0.05
PP_MAX_PX = 0.1  # against the principal point's stated sigma of 0.19 px with a 5 arcsec prior


@pytest.fixture(scope="module")
def ftheta():
    """Nominal directions [49, 3], true pixels [49, 2], the fit geometry and the truth."""
    config = load_config(CONFIG)
    sensor, geo = config.sensor, config.sim.geometry
    truth = CameraTruth(
        geo.focal_length_mm,
        sensor.pixel_pitch_um,
        sensor.width_px,
        sensor.height_px,
        tuple(geo.principal_offset_px),
        DistortionSpec(**geo.distortion.model_dump()),
        lens_spec(geo, sensor.width_px, sensor.height_px),
    )
    targets = field_points("grid", 7, sensor.width_px, sensor.height_px, 0.08)
    xy_mm = (targets - geometry.array_centre_px(sensor.width_px, sensor.height_px)) * (
        sensor.pixel_pitch_um * 1e-3
    )
    s_nom = np.column_stack([-xy_mm, np.full(len(xy_mm), sensor.focal_length_mm)])
    s_nom /= np.linalg.norm(s_nom, axis=1, keepdims=True)
    mis = tuple(geo.mounting_misalignment_deg)
    pixels = np.column_stack(project(geometry.apply_misalignment(s_nom, mis), truth))
    args = dict(
        pitch_um=sensor.pixel_pitch_um,
        width_px=sensor.width_px,
        height_px=sensor.height_px,
        focal_guess_mm=sensor.focal_length_mm,
        mounting_prior=MountingPrior(mis, 5.0),
    )
    return s_nom, pixels, args, truth


def _errors(ftheta, name: str, **options) -> tuple[float, np.ndarray]:
    s_nom, pixels, args, truth = ftheta
    fit = fit_camera_model(name, s_nom, pixels, **args, **options)
    return (fit.focal_mm - truth.focal_mm) * 1e3, fit.principal_point_px - truth.principal_point_px


def test_polynomial3_without_the_fifth_order_radial_term_biases_the_focal_length(ftheta):
    df_um, dpp_px = _errors(ftheta, "polynomial", order=3)
    assert df_um < -0.4  # the cause: the f-theta r^5 term goes into f
    assert np.all(np.abs(dpp_px) < PP_MAX_PX)


@pytest.mark.parametrize(
    "label", ["polynomial3r5", "polynomial5", "zernike"], ids=lambda label: label
)
def test_models_with_the_fifth_order_radial_term_recover_the_focal_length(ftheta, label):
    # polynomial5 and zernike with the prior also converge (they did not before the first solve
    # carried provisional prior rows)
    _, name, options = next(c for c in DEFAULT_CANDIDATES if c[0] == label)
    df_um, dpp_px = _errors(ftheta, name, **options)
    assert abs(df_um) < MAX_BIAS_UM
    assert np.all(np.abs(dpp_px) < PP_MAX_PX)


def test_polynomial_radial_order_is_checked():
    fields = PolynomialDistortion(3, 10.0, radial_order=7)
    assert fields.names[-2:] == ["radial_r5", "radial_r7"]
    # (x, y) r^4 at (1, 2) normalised: r^4 = 25
    xy = np.array([[10.0, 20.0]])
    d = np.zeros(fields.n_params)
    d[fields.names.index("radial_r5")] = 1.0
    assert np.allclose(fields.delta(xy, d), [[25.0, 50.0]])
    for bad in (4, 3, 11):
        with pytest.raises(AnalysisError, match="radial_order"):
            PolynomialDistortion(3, 10.0, radial_order=bad)


@pytest.mark.parametrize("seed", [2, 4])
def test_selection_keeps_the_radial_term_when_the_hold_out_ties(ftheta, seed):
    # noise of the reduced plan (0.0105 px); seeds 2 and 4 give polynomial3 the lower hold-out,
    # by less than the tie: the pick is still polynomial3r5, whose focal length is unbiased
    s_nom, pixels, args, _ = ftheta
    candidates = [c for c in DEFAULT_CANDIDATES if c[0] in ("polynomial3", "polynomial3r5")]
    noisy = pixels + np.random.default_rng(seed).normal(0.0, 0.0105, pixels.shape)
    selection = select_model(s_nom, noisy, candidates=candidates, **args)
    scores = {s.label: s for s in selection.scores}
    assert scores["polynomial3"].heldout_rms_px < scores["polynomial3r5"].heldout_rms_px
    assert selection.best_label == "polynomial3r5"
    assert "polynomial3" in selection.spread("polynomial3r5")["models"]
