"""Field-dependent ePSF helpers (`station.analysis.field_epsf`); the whole library is exercised
on a field-dependent PSF by tests/procedures/test_distortion_targets.py."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from station.analysis.field_epsf import ChiefRayCentroider, field_basis, field_h_of_pixels


def test_field_h_is_plus_minus_one_at_the_array_edges():
    h = field_h_of_pixels([[0.0, 0.0], [2000.0, 1000.0], [1000.0, 500.0]], 2001, 1001)
    np.testing.assert_allclose(h, [[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]], atol=1e-15)
    assert field_h_of_pixels([2000.0, 500.0], 2001, 1001).shape == (1, 2)


def test_field_basis_grows_with_the_number_of_references():
    h = np.array([[0.5, -0.25], [0.1, 0.2]])
    full = field_basis(h, 6)
    np.testing.assert_allclose(full[0], [1.0, 0.5, -0.25, 0.25, 0.0625, -0.125])
    assert field_basis(h, 5).shape == (2, 5)  # no cross term from the centre + 4 axis points
    # bit-exact: columns of one computation, and a constant: exact
    np.testing.assert_array_equal(field_basis(h, 3), full[:, :3])
    np.testing.assert_array_equal(field_basis(h, 1), np.ones((2, 1)))
    assert field_basis(h, 9).shape == (2, 6)


def test_chief_ray_centroider_moves_every_position_by_its_offset():
    def inner(windows, col0, row0, **kw):
        return SimpleNamespace(x_px=np.asarray(col0, float), y_px=np.asarray(row0, float), kw=kw)

    result = ChiefRayCentroider(inner, (0.25, -0.5))(None, [10, 20], [5, 6], saturation_adu=9)
    # bit-exact: 10 + 0.25 and 5 - 0.5 are exact in binary floating point
    np.testing.assert_array_equal(result.x_px, [10.25, 20.25])
    np.testing.assert_array_equal(result.y_px, [4.5, 5.5])
    assert result.kw == {"saturation_adu": 9}
