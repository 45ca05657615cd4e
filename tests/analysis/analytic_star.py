"""Analytic truth shared by the analysis tests: a pixel-integrated circular Gaussian star."""

import numpy as np
from scipy.special import erf


def gauss_pixels(x, y, col0, row0, h, w, sigma, flux=1.0):
    """Gaussian star (1-sigma `sigma` px) at sensor (x, y), integrated over each pixel of the
    window [h, w] whose pixel [0, 0] sits at (col0, row0); erf differences, no point sampling."""
    c = col0 + np.arange(w)
    r = row0 + np.arange(h)
    s2 = np.sqrt(2) * sigma
    ex = 0.5 * (erf((c + 0.5 - x) / s2) - erf((c - 0.5 - x) / s2))
    ey = 0.5 * (erf((r + 0.5 - y) / s2) - erf((r - 0.5 - y) / s2))
    return flux * ey[:, None] * ex[None, :]
