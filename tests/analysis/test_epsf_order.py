"""Model order of the pupil ePSF model chosen from the data (`station.analysis.epsf_order`).

Synthetic M = 4 reference grids (7 x 7 px windows, 2e5 ADU a window, noise-free renders of
`sim_backend`) scored against a stated noise (2.5 ADU read noise, 2 e-/ADU, 10 frames per grid
image): with the truth inside the candidate family, the selection adds the missing terms, recovers
their values and reaches the noise; with the family cut short it says that it does not.
Diffusion has no simulator option yet: its bench averages renders over a Gaussian kernel
(Gauss-Hermite nodes), which is exactly what charge diffusion does to the ePSF.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_backend.optics import OpticsSpec
from sim_backend.spot import PixelSpec, SpotRenderer
from station.analysis.centroid import NoiseModel
from station.analysis.epsf import build_reference_epsf
from station.analysis.epsf_model import PupilOptics, _Engine, fit_pupil_model
from station.analysis.epsf_order import (
    noise_reached,
    reference_variance,
    select_model_order,
)

X0 = Y0 = 100
NOISE = NoiseModel(read_noise_adu=2.5, gain_e_per_adu=2.0, bias_adu=0.0)
N_FRAMES = 10
FLUX_ADU = 2e5
OPTICS = PupilOptics(1.2, 10.0)


def _grid(render, m=4):
    """Reference ePSF of `render(x, y, roi)` at the M x M sub-pixel grid."""
    offs = -0.5 + np.arange(m) / m
    dx, dy = (a.ravel() for a in np.meshgrid(offs, offs))
    imgs = np.array([render(X0 + a, Y0 + b, (X0 - 3, Y0 - 3, 7, 7)) for a, b in zip(dx, dy)])
    return build_reference_epsf(imgs, dx, dy)


def _renderer(zernike, pixel=None):
    rend = SpotRenderer(OpticsSpec(1.2, (600.0,), (1.0,), zernike), pixel or PixelSpec(10.0, 0.81))
    return lambda x, y, roi: rend.render(x, y, roi, FLUX_ADU)


def _select(reference, **kw):
    base = fit_pupil_model(reference, OPTICS)
    return select_model_order(reference, base, reference_variance(reference, NOISE, N_FRAMES), **kw)


def test_default_pixel_path_is_the_plain_aperture():
    engine = _Engine(OPTICS, 7, 4)
    factors = engine.pixel_factors(0.9)
    assert len(factors) == 2
    # bit-exact: one machine, the same operations in the same order: exact by design
    assert np.array_equal(
        factors[0] * factors[1], np.sinc(0.9 * engine.kx) * np.sinc(0.9 * engine.ky)
    )
    # a zero gradient and zero diffusion given explicitly are the same path
    assert np.array_equal(
        engine.epsf(np.zeros(6), 0.9, 0.1, 0.0),
        engine.epsf(np.zeros(6), 0.9, 0.1, 0.0, (0.0, 0.0, 0.0)),
    )


def test_noise_reached_bound():
    assert noise_reached(1.0, 700) and noise_reached(1.2, 700)
    assert not noise_reached(1.3, 700)


@pytest.fixture(scope="module")
def trefoil_reference():
    return _grid(_renderer({4: 0.6, 9: 0.05}))


def test_unmodelled_trefoil_is_added(trefoil_reference):
    sel = _select(trefoil_reference)
    print(f"\ntrefoil: chi2/dof {sel.chi2_dof:.3g}, steps {[s.to_dict() for s in sel.steps]}")
    assert sel.steps[0].chi2 / sel.steps[0].dof > 100  # the base set misses it by far
    assert 9 in sel.model.optics.noll
    assert sel.model.zernike_waves_rms[9] == pytest.approx(0.05, abs=0.002)
    assert sel.reached_noise
    assert sel.residual.shape == trefoil_reference.samples.shape


def test_family_cut_short_says_so(trefoil_reference):
    sel = _select(trefoil_reference, candidates_noll=(), candidates_pixel=())
    assert len(sel.steps) == 1
    assert not sel.reached_noise
    assert sel.chi2_dof > 100


def test_intra_pixel_gradient_is_added():
    n, gx, gy = 40, 0.3, -0.2
    c = (np.arange(n) + 0.5) / n - 0.5
    u, v = np.meshgrid(c, c)  # row 0 at the pixel's top edge (y = -0.5)
    inside = (np.abs(u) <= 0.45) & (np.abs(v) <= 0.45)
    rmap = np.where(inside, (1 + gx * u) * (1 + gy * v), 0.0)
    pixel = PixelSpec(10.0, 1.0, response_map=rmap / rmap.max())
    sel = _select(_grid(_renderer({4: 0.6}, pixel)))
    o = sel.model.optics
    print(f"\ngradient: chi2/dof {sel.chi2_dof:.3g}, {o.gradient_x_per_px}, {o.gradient_y_per_px}")
    assert o.gradient_x_per_px == pytest.approx(gx, abs=0.03)
    assert o.gradient_y_per_px == pytest.approx(gy, abs=0.03)
    assert sel.reached_noise


def test_charge_diffusion_is_added():
    sigma_px = 0.15
    nodes, weights = np.polynomial.hermite_e.hermegauss(5)
    weights = weights / weights.sum()
    plain = _renderer({4: 0.6})

    def diffused(x, y, roi):
        return sum(
            wi * wj * plain(x + sigma_px * ni, y + sigma_px * nj, roi)
            for ni, wi in zip(nodes, weights)
            for nj, wj in zip(nodes, weights)
        )

    sel = _select(_grid(diffused))
    var = sel.model.optics.diffusion_var_px2
    print(f"\ndiffusion: chi2/dof {sel.chi2_dof:.3g}, sigma {np.sqrt(var):.4f} px")
    assert np.sqrt(var) == pytest.approx(sigma_px, abs=0.01)
    assert sel.reached_noise
