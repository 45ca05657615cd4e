"""Zernike polynomials, Noll-indexed and Noll-normalised.

With Noll normalisation the RMS of ``Z_j`` over the unit disc is 1, so a coefficient in waves is
the RMS wavefront error of that term in waves. Index ``j >= 1``: 1 piston, 2/3 x/y tilt,
4 defocus, 5/6 astigmatism, 7/8 y/x coma, 11 spherical. For ``m != 0`` even ``j`` carries
``cos(m theta)`` and odd ``j`` carries ``sin(m theta)``; ``theta`` is measured from pupil x.
"""

from __future__ import annotations

from collections.abc import Mapping
from math import factorial

import numpy as np


def noll_to_nm(j: int) -> tuple[int, int]:
    """Radial order ``n`` and signed azimuthal order ``m`` of Noll index ``j`` (m < 0: sine)."""
    if j < 1:
        raise ValueError(f"Noll index must be >= 1, got {j}")
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    first = n * (n + 1) // 2 + 1  # Noll index of the first term of order n
    k = j - first  # 0 .. n
    # |m| within order n runs 0, 2, 2, 4, 4, ... (n even) or 1, 1, 3, 3, ... (n odd)
    m_abs = 2 * ((k + 1) // 2) if n % 2 == 0 else 2 * (k // 2) + 1
    if m_abs == 0:
        return n, 0
    return n, m_abs if j % 2 == 0 else -m_abs


def radial(n: int, m_abs: int, rho: np.ndarray) -> np.ndarray:
    """Zernike radial polynomial ``R_n^|m|(rho)``."""
    out = np.zeros_like(rho, dtype=np.float64)
    for s in range((n - m_abs) // 2 + 1):
        c = (-1) ** s * factorial(n - s)
        c /= factorial(s) * factorial((n + m_abs) // 2 - s) * factorial((n - m_abs) // 2 - s)
        out += c * rho ** (n - 2 * s)
    return out


def zernike(j: int, rho: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Noll-normalised Zernike term ``Z_j`` at polar pupil coordinates (rho in unit-disc radii)."""
    n, m = noll_to_nm(j)
    r = radial(n, abs(m), rho)
    if m == 0:
        return np.sqrt(n + 1.0) * r
    norm = np.sqrt(2.0 * (n + 1))
    return norm * r * (np.cos(m * theta) if m > 0 else np.sin(-m * theta))


def wavefront_waves(
    coefficients: Mapping[int, float], rho: np.ndarray, theta: np.ndarray
) -> np.ndarray:
    """Wavefront in waves: sum of ``c_j Z_j`` over the given Noll coefficients (waves RMS)."""
    w = np.zeros(np.broadcast(rho, theta).shape, dtype=np.float64)
    for j, c in coefficients.items():
        if c != 0.0:
            w += c * zernike(int(j), rho, theta)
    return w
