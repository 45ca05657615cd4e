"""Noll-indexed, Noll-normalised Zernike polynomials."""

from __future__ import annotations

import numpy as np
import pytest

from sim_backend.zernike import noll_to_nm, wavefront_waves, zernike

NOLL_TABLE = {1: (0, 0), 2: (1, 1), 3: (1, -1), 4: (2, 0), 5: (2, -2), 6: (2, 2), 7: (3, -1),
              8: (3, 1), 9: (3, -3), 10: (3, 3), 11: (4, 0), 12: (4, 2), 13: (4, -2),
              22: (6, 0)}  # fmt: skip


@pytest.mark.parametrize("j, nm", NOLL_TABLE.items())
def test_noll_table(j, nm):
    assert noll_to_nm(j) == nm


def test_orthonormal_on_the_unit_disc():
    """Gram matrix of Z_1..Z_21 by Gauss-Legendre (radius) x uniform (angle) quadrature."""
    nodes, weights = np.polynomial.legendre.leggauss(32)
    rho = 0.5 * (nodes + 1.0)
    w_rho = 0.5 * weights * rho  # area element rho d rho
    theta = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    r, t = np.meshgrid(rho, theta)
    w = np.outer(np.full(theta.size, 2 * np.pi / theta.size), w_rho) / np.pi
    basis = np.stack([zernike(j, r, t) for j in range(1, 22)])
    gram = np.einsum("iab,jab,ab->ij", basis, basis, w)
    assert np.allclose(gram, np.eye(21), atol=1e-12)


def test_defocus_and_coma_forms():
    rho = np.linspace(0, 1, 7)
    theta = np.full(7, 0.3)
    assert np.allclose(zernike(4, rho, theta), np.sqrt(3) * (2 * rho**2 - 1))
    assert np.allclose(zernike(8, rho, theta), np.sqrt(8) * (3 * rho**3 - 2 * rho) * np.cos(0.3))
    assert np.allclose(wavefront_waves({4: 0.5, 8: 0.0}, rho, theta), 0.5 * zernike(4, rho, theta))


def test_bad_index():
    with pytest.raises(ValueError):
        noll_to_nm(0)
