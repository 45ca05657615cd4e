"""Analytic truth shared by the analysis tests: a pixel-integrated circular Gaussian star.

The truth is astropy's `Gaussian2D` integrated over each pixel by Gauss-Legendre quadrature
(`NODES_PER_PX` nodes per axis), not the erf formula of the Gaussian centroider, so the centroid
tests do not share the code they test. The quadrature agrees with the exact pixel integral to
1e-14 of the peak pixel for sigma >= 0.25 px (tests/analysis/test_analytic_star.py).
"""

import numpy as np
from astropy.modeling.models import Gaussian2D
from numpy.polynomial.legendre import leggauss

NODES_PER_PX = 16
_NODES, _WEIGHTS = leggauss(NODES_PER_PX)
OFFSETS_PX = 0.5 * _NODES  # quadrature nodes across one pixel, about its centre
WEIGHTS = 0.5 * _WEIGHTS  # their weights (sum 1: the pixel is 1 px wide)


def gauss_pixels(x, y, col0, row0, h, w, sigma, flux=1.0):
    """Gaussian star (1-sigma `sigma` px, total `flux`) at sensor (x, y), integrated over each
    pixel of the window [h, w] whose pixel [0, 0] sits at (col0, row0); no point sampling."""
    cols = (col0 + np.arange(w))[:, None] + OFFSETS_PX  # [w, node]
    rows = (row0 + np.arange(h))[:, None] + OFFSETS_PX  # [h, node]
    amplitude = flux / (2.0 * np.pi * sigma**2)
    values = Gaussian2D.evaluate(
        cols[None, None, :, :], rows[:, :, None, None], amplitude, x, y, sigma, sigma, 0.0
    )  # [h, node, w, node]
    return np.einsum("anbm,n,m->ab", values, WEIGHTS, WEIGHTS)
