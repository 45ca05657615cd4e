"""Pupil-phase + pixel-aperture ePSF model: Zernike basics, recovery of the simulator's optics
from the 4 x 4 reference grid, and the model-based estimate of the grid's actual offsets and
lamp fluxes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sim_backend.optics import OpticsSpec
from sim_backend.spot import PixelSpec, SpotRenderer
from station.analysis.centroiders import make_centroider
from station.analysis.epsf import build_reference_epsf
from station.analysis.epsf_model import (
    PupilOptics,
    fit_pupil_model,
    noll_to_nm,
    register_with_pupil_model,
    zernike,
)

X0 = Y0 = 100


def test_noll_indices_and_unit_rms():
    assert [noll_to_nm(j) for j in (1, 2, 3, 4, 5, 6, 7, 8, 11)] == [
        (0, 0),
        (1, 1),
        (1, -1),
        (2, 0),
        (2, -2),
        (2, 2),
        (3, -1),
        (3, 1),
        (4, 0),
    ]
    n = 801
    yy, xx = np.mgrid[-1 : 1 : n * 1j, -1 : 1 : n * 1j]
    rho, theta = np.hypot(xx, yy), np.arctan2(yy, xx)
    inside = rho <= 1
    z4, z8 = zernike(4, rho, theta)[inside], zernike(8, rho, theta)[inside]
    assert np.sqrt(np.mean(z4**2)) == pytest.approx(1.0, rel=5e-3)
    assert np.sqrt(np.mean(z8**2)) == pytest.approx(1.0, rel=5e-3)
    assert abs(np.mean(z4 * z8)) < 5e-3


def grid(rend, dx, dy):
    return np.array(
        [
            rend.render(X0 + a, Y0 + b, (X0 - 3, Y0 - 3, 7, 7), 1e5)
            for a, b in zip(dx, dy, strict=True)
        ]
    )


@pytest.fixture(scope="module")
def coma_bench():
    rend = SpotRenderer(OpticsSpec(1.2, (600.0,), (1.0,), {4: 0.6, 8: 0.05}), PixelSpec(10.0, 0.81))
    offs = -0.5 + np.arange(4) / 4
    dx, dy = (a.ravel() for a in np.meshgrid(offs, offs))
    return rend, dx, dy, PupilOptics(1.2, 10.0)


def test_model_recovers_simulator_optics(coma_bench):
    rend, dx, dy, optics = coma_bench
    model = fit_pupil_model(build_reference_epsf(grid(rend, dx, dy), dx, dy), optics)
    z = model.zernike_waves_rms
    assert abs(z[4]) == pytest.approx(0.6, abs=0.01)  # defocus sign is not observable alone
    # |coma| only: the model's pupil-to-image orientation may differ from the simulator's by
    # 180 degrees, which flips the sign of odd terms
    assert abs(z[8]) == pytest.approx(0.05, abs=0.005)
    assert max(abs(z[j]) for j in (5, 6, 7, 11)) < 0.01
    assert model.fill_factor == pytest.approx(0.81, abs=0.01)
    assert model.rms_residual < 1e-3


@pytest.mark.parametrize("defocus_waves", [0.6, -0.6])
def test_the_fit_reports_the_twin_with_defocus_positive(coma_bench, defocus_waves):
    """On the model's centro-symmetric pupil a wavefront and its twin (every even-order term
    negated) give one PSF, so the sign the fit lands on is rounding's choice; it reports the
    twin with defocus >= 0 whatever the truth's sign, and both twins tabulate the same ePSF."""
    _, dx, dy, optics = coma_bench
    rend = SpotRenderer(
        OpticsSpec(1.2, (600.0,), (1.0,), {4: defocus_waves, 8: 0.05}), PixelSpec(10.0, 0.81)
    )
    reference = build_reference_epsf(grid(rend, dx, dy), dx, dy)
    model = fit_pupil_model(reference, optics)
    assert model.zernike_waves_rms[4] == pytest.approx(0.6, abs=0.01)
    flipped = {
        j: -c if noll_to_nm(j)[0] % 2 == 0 else c for j, c in model.zernike_waves_rms.items()
    }
    twin = replace(model, zernike_waves_rms=flipped)
    table = model.tabulate(reference, 4, residual_correction=False).samples
    twin_table = twin.tabulate(reference, 4, residual_correction=False).samples
    assert np.abs(twin_table - table).max() <= 1e-9 * table.max()


def test_offsets_and_fluxes_estimated_from_the_grid(coma_bench):
    rend, dx, dy, optics = coma_bench
    rng = np.random.default_rng(3)
    ex, ey = rng.normal(0, 0.02, dx.size), rng.normal(0, 0.02, dy.size)
    lamp = 1.0 + rng.normal(0, 0.02, dx.size)
    imgs = grid(rend, dx + ex, dy + ey) * lamp[:, None, None]
    est, _ = register_with_pupil_model(imgs, dx, dy, optics, n_iter=2)
    err = np.hypot((est.dx_px - dx) - (ex - ex.mean()), (est.dy_px - dy) - (ey - ey.mean()))
    injected = np.hypot(ex - ex.mean(), ey - ey.mean())
    rel = lamp / lamp.mean()
    print(
        f"\noffset error RMS {np.sqrt(np.mean(err**2)):.4f} px (injected "
        f"{np.sqrt(np.mean(injected**2)):.4f}); flux error RMS "
        f"{np.std(est.relative_flux - rel):.4f} (injected {np.std(rel - 1):.4f})"
    )
    assert np.sqrt(np.mean(err**2)) < 0.5 * np.sqrt(np.mean(injected**2))
    assert np.std(est.relative_flux - rel) < 0.7 * np.std(rel - 1)  # measured 0.53
    # what it buys: the resampling S-curve with the corrected reference
    t = np.linspace(-0.5, 0.5, 11)
    tx, ty = (a.ravel() for a in np.meshgrid(t, t))
    win = np.array(
        [
            rend.render(X0 + a, Y0 + b, (X0 - 2, Y0 - 2, 5, 5), 1e5)
            for a, b in zip(tx, ty, strict=True)
        ]
    )

    def s_rms(ref):
        res = make_centroider("resampling", ref)(win, X0 - 2, Y0 - 2)
        return max(np.std(res.x_px - X0 - tx), np.std(res.y_px - Y0 - ty))

    naive = s_rms(build_reference_epsf(imgs, dx, dy))
    fixed = s_rms(build_reference_epsf(imgs, dx, dy, actual=est))
    print(f"resampling systematic RMS: naive {naive:.4f} px, estimated offsets {fixed:.4f} px")
    assert fixed < 0.4 * naive
