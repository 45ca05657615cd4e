"""The checked least-squares solve (`station.analysis.linear_solve`): a determined design gives
`np.linalg.lstsq`'s solution; an undetermined one (a singular value of the column-scaled design at
or below 1e-10 of the largest) is an `AnalysisError` naming the quantity, never a solution."""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis.linear_solve import (
    RELATIVE_SINGULAR_MIN,
    normal_inverse,
    require_invertible,
    require_small,
    solve_least_squares,
)
from station.errors import AnalysisError


def _design(n: int = 40, seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, n)
    return np.column_stack([np.ones(n), x, x**2, np.sin(3 * x)])


def test_well_posed_matches_lstsq_one_and_several_targets():
    a = _design()
    rng = np.random.default_rng(5)
    b = rng.normal(size=(len(a), 3))
    fit = solve_least_squares(a, b, "a test fit", "acquire more")
    expected = np.linalg.lstsq(a, b, rcond=None)[0]
    np.testing.assert_allclose(fit.coef, expected, rtol=1e-10, atol=1e-10 * np.abs(expected).max())
    one = solve_least_squares(a, b[:, 0], "a test fit", "acquire more")
    np.testing.assert_allclose(one.coef, expected[:, 0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(one.normal_inverse, np.linalg.inv(a.T @ a), rtol=1e-9)
    np.testing.assert_allclose(normal_inverse(a, "q", "a"), np.linalg.inv(a.T @ a), rtol=1e-9)
    assert one.dof == len(a) - 4
    resid = b[:, 0] - a @ expected[:, 0]
    assert one.residual_ss == pytest.approx(resid @ resid, rel=1e-10)


def test_column_scaling_keeps_a_badly_scaled_but_determined_design():
    a = _design() * np.array([1e8, 1.0, 1e-6, 1e3])  # units differ by 14 decades
    b = a @ np.array([1e-8, 2.0, 3e6, -1e-3])
    fit = solve_least_squares(a, b, "a scaled fit", "acquire more")
    np.testing.assert_allclose(fit.coef, [1e-8, 2.0, 3e6, -1e-3], rtol=1e-9)


def test_rank_deficient_design_names_the_quantity_and_the_columns():
    a = _design()
    dependent = np.column_stack([a, 3.0 * a[:, 1] - a[:, 0]])  # exactly dependent
    with pytest.raises(AnalysisError, match="the test quantity is not determined") as info:
        solve_least_squares(dependent, a[:, 1], "the test quantity", "scan more", list("abcde"))
    message = str(info.value)
    assert "scan more" in message and "b" in message.split("involves")[1]
    # nearly dependent: below the 1e-10 rule, which lstsq (rcond ~ 1e-14) would solve
    noise = np.random.default_rng(1).normal(size=len(a)) * 1e-13
    nearly = np.column_stack([a, a[:, 1] + noise])
    s = np.linalg.svd(nearly / np.linalg.norm(nearly, axis=0), compute_uv=False)
    assert s[-1] / s[0] < RELATIVE_SINGULAR_MIN
    assert np.linalg.matrix_rank(nearly) == 5  # numpy's own rank keeps it
    with pytest.raises(AnalysisError, match="not determined"):
        solve_least_squares(nearly, a[:, 1], "the test quantity", "scan more")


def test_zero_column_too_few_rows_and_non_finite_are_errors():
    a = _design()
    with pytest.raises(AnalysisError, match="do not constrain z"):
        solve_least_squares(np.column_stack([a, np.zeros(len(a))]), a[:, 1], "q", "x", "abcdz")
    with pytest.raises(AnalysisError, match="3 equations for 4 unknowns"):
        solve_least_squares(a[:3], a[:3, 1], "q", "x")
    b = a[:, 1].copy()
    b[4] = np.nan
    with pytest.raises(AnalysisError, match="non-finite"):
        solve_least_squares(a, b, "q", "x")


def test_square_check_and_the_sanity_guard():
    require_invertible(np.array([[2.0, 0.1], [0.1, 1e-6]]), "a 2 x 2", "x")  # scaled: fine
    with pytest.raises(AnalysisError, match="a 2 x 2 is singular"):
        require_invertible(np.array([[1.0, 2.0], [2.0, 4.0]]), "a 2 x 2", "x")
    require_small("an error", [0.3, -0.99])
    with pytest.raises(AnalysisError, match="an error reaches 2.5 px"):
        require_small("an error", [0.3, -2.5])
    with pytest.raises(AnalysisError, match="an error is not finite"):
        require_small("an error", [0.3, np.inf])
