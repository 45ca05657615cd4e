"""An intra-pixel sensitivity gradient in the pupil model's registration
(`epsf_model.register_with_pupil_model`, `fit_pupil_model` with free pixel terms).

Noise-free M = 4 grid (7 x 7 px windows, 2e5 ADU a window) rendered by `sim_backend` with the
gradient 1 + 0.3 u - 0.2 v on the 0.9 px active area and 0.006 px RMS stage errors (seed 1):
registered from a model whose gradient starts at 0.7 of the truth (what the order selection
finds after a gradient-free registration), the offsets and the gradient close in together.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sim_backend.optics import OpticsSpec
from sim_backend.spot import PixelSpec, SpotRenderer
from station.analysis.epsf import build_reference_epsf
from station.analysis.epsf_model import PupilOptics, fit_pupil_model, register_with_pupil_model

GRADIENT = (0.3, -0.2)  # per px
X0 = Y0 = 100


def _grid(stage_px):
    """Images, commanded and true offsets (px, mean error 0) for stage errors of ``stage_px``."""
    rend = SpotRenderer(
        OpticsSpec(1.2, (600.0,), (1.0,), {4: 0.6}),
        PixelSpec(10.0, 0.81, response_gradient_per_px=GRADIENT),
    )
    offs = -0.5 + np.arange(4) / 4
    dx, dy = (a.ravel() for a in np.meshgrid(offs, offs))
    err_x, err_y = np.random.default_rng(1).normal(0.0, stage_px, (2, dx.size))
    imgs = np.array(
        [
            rend.render(X0 + a, Y0 + b, (X0 - 3, Y0 - 3, 7, 7), 2e5)
            for a, b in zip(dx + err_x, dy + err_y, strict=True)
        ]
    )
    return imgs, dx, dy, dx + err_x - err_x.mean(), dy + err_y - err_y.mean()


@pytest.fixture(scope="module")
def grid():
    return _grid(0.006)


def test_fit_frees_the_optics_gradient():
    imgs, dx, dy, _, _ = _grid(0.0)
    ref = build_reference_epsf(imgs, dx, dy)
    optics = PupilOptics(1.2, 10.0, gradient_x_per_px=0.21, gradient_y_per_px=-0.14)
    o = fit_pupil_model(ref, optics).optics
    assert o.gradient_x_per_px == pytest.approx(GRADIENT[0], abs=0.005)
    assert o.gradient_y_per_px == pytest.approx(GRADIENT[1], abs=0.005)
    # without pixel terms the fit is the plain aperture's, as before
    assert fit_pupil_model(ref, PupilOptics(1.2, 10.0)).optics == PupilOptics(1.2, 10.0)


def test_registration_recovers_gradient_and_offsets(grid):
    imgs, dx, dy, true_x, true_y = grid
    optics = replace(PupilOptics(1.2, 10.0), gradient_x_per_px=0.21, gradient_y_per_px=-0.14)
    actual, model = register_with_pupil_model(imgs, dx, dy, optics, relative_flux=np.ones(16))
    o = model.optics
    err_px = np.hypot(actual.dx_px - true_x, actual.dy_px - true_y)
    rms_px = np.sqrt(np.mean(err_px**2))
    print(f"\ngradient {o.gradient_x_per_px:.4f} {o.gradient_y_per_px:.4f}, offsets {rms_px:.5f}")
    assert o.gradient_x_per_px == pytest.approx(GRADIENT[0], abs=0.012)
    assert o.gradient_y_per_px == pytest.approx(GRADIENT[1], abs=0.012)
    assert rms_px < 0.001
