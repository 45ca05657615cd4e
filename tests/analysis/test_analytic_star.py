"""The analytic star of the analysis tests (Gauss-Legendre quadrature of astropy's `Gaussian2D`)
against an adaptive integral (scipy `dblquad`) of the Gaussian written out here."""

from __future__ import annotations

import math

import pytest
from analytic_star import gauss_pixels
from scipy.integrate import dblquad


@pytest.mark.parametrize("sigma", [0.25, 0.45, 0.8])
def test_quadrature_matches_an_adaptive_pixel_integral(sigma):
    x, y, flux = 2.37, 1.81, 1000.0
    peak = flux / (2 * math.pi * sigma**2)

    def star(xx: float, yy: float) -> float:
        return peak * math.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))

    image = gauss_pixels(x, y, 0, 0, 4, 5, sigma, flux)
    for row, col in [(2, 2), (1, 3), (2, 1), (0, 4), (3, 0)]:  # peak, neighbours, far tails
        exact, _ = dblquad(
            lambda yy, xx: star(xx, yy),
            col - 0.5, col + 0.5, row - 0.5, row + 0.5,
            epsabs=1e-16 * flux, epsrel=1e-13,
        )  # fmt: skip
        assert image[row, col] == pytest.approx(exact, rel=1e-9, abs=1e-14 * image.max())
    big = gauss_pixels(x, y, -10, -10, 25, 25, sigma, flux)
    assert big.sum() == pytest.approx(flux, rel=1e-12)  # the whole star is in the window
