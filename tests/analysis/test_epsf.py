"""Reference ePSF: interleaving geometry and sign convention, normalisation, run-file dict,
offset/flux estimation from the data, spectrum diagnostics. Truth: a pixel-integrated Gaussian
(erf differences), defined here."""

from __future__ import annotations

import analytic_star
import numpy as np
import pytest

from sim_backend.spot import grid_offsets_px
from station.analysis.epsf import GridOffsets, ReferenceEpsf, build_reference_epsf, epsf_spectrum
from station.errors import AnalysisError

SIGMA = 0.45


def grid_images(dx, dy, star=(3.0, 3.0), size=7, flux=1000.0, sigma=SIGMA):
    return np.array(
        [
            analytic_star.gauss_pixels(star[0] + a, star[1] + b, 0, 0, size, size, sigma, flux)
            for a, b in zip(dx, dy, strict=True)
        ]
    )


def test_interleave_geometry_and_sign_convention():
    dx, dy = grid_offsets_px(4)
    ref = build_reference_epsf(grid_images(dx, dy), dx, dy)
    assert ref.samples.shape == (28, 28)
    assert ref.oversampling == 4 and ref.spacing_px == 0.25
    assert ref.origin_x_px == pytest.approx(-3.25) and ref.origin_y_px == pytest.approx(-3.25)
    u, v = ref.grid_px()
    assert u[-1] == pytest.approx(3.5)
    # each sample is the ePSF at (pixel centre - star - d): compare with the analytic ePSF
    # (a pixel-integrated Gaussian centred on the star), the star being at the window centre
    truth = np.array(
        [[analytic_star.gauss_pixels(-uu, -vv, 0, 0, 1, 1, SIGMA)[0, 0] for uu in u] for vv in v]
    )
    scale = ref.samples.sum() / truth.sum()
    np.testing.assert_allclose(ref.samples, truth * scale, atol=1e-12)
    assert ref.samples.sum() == pytest.approx(16.0)
    assert ref.flux_adu == pytest.approx(1000.0, rel=1e-3)
    # symmetric ePSF about the star: the grid's reference centroid is 0 (eq. 10)
    assert ref.centroid_x_px == pytest.approx(0.0, abs=1e-9)


def test_reference_position_and_centroid_follow_star():
    dx, dy = grid_offsets_px(4)
    imgs = grid_images(dx, dy, star=(3.2, 2.9))
    ref = build_reference_epsf(imgs, dx, dy)  # reference position assumed at the centre
    assert ref.centroid_x_px == pytest.approx(0.2, abs=1e-6)
    assert ref.centroid_y_px == pytest.approx(-0.1, abs=1e-6)
    ref2 = build_reference_epsf(imgs, dx, dy, star_x=3.2, star_y=2.9)
    assert ref2.origin_x_px == pytest.approx(-3.45)
    assert ref2.centroid_x_px == pytest.approx(0.0, abs=1e-6)


def test_dict_round_trip():
    dx, dy = grid_offsets_px(4)
    ref = build_reference_epsf(grid_images(dx, dy), dx, dy, half_width=8.0)
    d = ref.to_dict()
    assert all(isinstance(v, (np.ndarray, int, float, dict, type(None))) for v in d.values())
    back = ReferenceEpsf.from_dict(d)
    # bit-exact: dict round trip: exact
    np.testing.assert_array_equal(back.samples, ref.samples)
    assert back.to_dict()["provenance"] == d["provenance"]
    assert (back.origin_x_px, back.half_width, back.oversampling) == (-3.25, 8.0, 4)


def test_bad_grid_raises():
    dx, dy = grid_offsets_px(4)
    with pytest.raises(AnalysisError, match="M equal steps"):
        build_reference_epsf(grid_images(dx, dy), dx * 1.1 + 0.013, dy)
    with pytest.raises(AnalysisError, match="one image per grid node"):
        build_reference_epsf(grid_images(dx, dy)[:-1], dx[:-1], dy[:-1])
    with pytest.raises(AnalysisError, match="no signal"):
        build_reference_epsf(np.zeros((16, 7, 7)), dx, dy)


def test_known_offsets_and_flux_correct_stage_and_lamp_errors():
    """With the actual offsets and lamp fluxes, the table is moved back to the nominal grid."""
    dx, dy = grid_offsets_px(4)
    rng = np.random.default_rng(3)
    ex = rng.normal(0, 0.02, dx.size)
    ey = rng.normal(0, 0.02, dy.size)
    lamp = 1.0 + rng.normal(0, 0.02, dx.size)
    imgs = grid_images(dx + ex, dy + ey) * lamp[:, None, None]
    exact = build_reference_epsf(grid_images(dx, dy), dx, dy)
    naive = build_reference_epsf(imgs, dx, dy)
    actual = GridOffsets(dx + ex, dy + ey, lamp / lamp.mean(), method="known")
    fixed = build_reference_epsf(imgs, dx, dy, actual=actual)
    err_naive = np.abs(naive.samples - exact.samples).max()
    err_fixed = np.abs(fixed.samples - exact.samples).max()
    assert err_fixed < 0.25 * err_naive
    assert "dx_estimated_px" in fixed.provenance


def test_spectrum_diagnostics_flag_undersampled_grid():
    dx, dy = grid_offsets_px(4)
    wide = epsf_spectrum(build_reference_epsf(grid_images(dx, dy, sigma=0.8), dx, dy))
    sharp = epsf_spectrum(build_reference_epsf(grid_images(dx, dy, sigma=0.25), dx, dy))
    assert wide.power.shape == (28, 28) and wide.nyquist_cpp == 2.0
    assert wide.fraction_above_nyquist < sharp.fraction_above_nyquist
    assert wide.enough and wide.recommended_m is not None and wide.recommended_m <= 4
    assert not sharp.enough
    assert sharp.recommended_m is None or sharp.recommended_m > 4
    # fractions decrease with M
    f = [sharp.fraction_above[m] for m in (2, 4, 8, 16)]
    assert all(a >= b for a, b in zip(f, f[1:], strict=False))
