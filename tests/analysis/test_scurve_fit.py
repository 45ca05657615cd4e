"""S-curve fit: recovers a rotated/scaled linear part without absorbing the periodic error."""

import numpy as np
import pytest

from station.analysis.scurve import error_stats, fit_scurve, resolvable_harmonics
from station.errors import AnalysisError


def _grid():
    dx, dy = np.meshgrid(np.arange(21) * 0.1 - 1.0, np.arange(11) * 0.1 - 0.5)
    return np.column_stack([dx.ravel(), dy.ravel()])


def test_fit_recovers_rotation_scale_and_the_scurve():
    commanded = _grid()
    angle = np.radians(0.7)
    matrix = 1.002 * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    true = np.array([100.3, 50.1]) + commanded @ matrix.T
    scurve = np.column_stack(
        [0.04 * np.sin(2 * np.pi * true[:, 0]), 0.03 * np.sin(2 * np.pi * true[:, 1])]
    )
    fit = fit_scurve(commanded, true + scurve)
    assert fit.rotation_deg == pytest.approx(0.7, abs=1e-3)
    assert fit.scale == pytest.approx(1.002, abs=1e-4)
    np.testing.assert_allclose(
        fit.errors_px - fit.errors_px.mean(0), scurve - scurve.mean(0), atol=2e-4
    )
    assert fit.stats.rms_x_px == pytest.approx(0.04 / np.sqrt(2), rel=0.02)
    assert fit.stats.pv_x_px == pytest.approx(0.08, rel=0.05)


def test_without_harmonics_a_linear_fit_would_absorb_part_of_the_scurve():
    commanded = _grid()
    true = np.array([10.0, 10.0]) + commanded
    measured = true + np.column_stack([0.04 * np.sin(2 * np.pi * true[:, 0]), 0 * true[:, 1]])
    joint = fit_scurve(commanded, measured)
    naive = fit_scurve(commanded, measured, n_harmonics=0)
    assert abs(joint.matrix[0, 0] - 1.0) < 1e-3
    assert abs(naive.matrix[0, 0] - 1.0) > 0.01  # the linear-only fit takes scale from the S-curve


def test_fixed_matrix_and_random_error():
    commanded = _grid()
    rng = np.random.default_rng(3)
    frames = (commanded + 5.0)[:, None, :] + rng.normal(0, 0.01, (len(commanded), 20, 2))
    fit = fit_scurve(commanded, frames.mean(1), frames, fixed_matrix=np.eye(2))
    np.testing.assert_allclose(fit.matrix, np.eye(2))
    # pooled single-frame std of 231 x 19 dof: relative error ~ 1/sqrt(2*4389) ~ 1 %
    assert fit.stats.random_x_px == pytest.approx(0.01, rel=0.05)
    assert error_stats(np.zeros((4, 2))).rms_x_px == 0.0


def test_too_few_points_is_a_clear_error():
    with pytest.raises(AnalysisError, match="at least"):
        fit_scurve(np.zeros((5, 2)), np.zeros((5, 2)))


def _reduced_grid():
    """The reduced grid scan of tests/procedures/test_scurve_default.py: step 0.25 px over
    1.0 x 0.5 px, i.e. x at -0.5..0.5 (4 distinct phases: -0.5 and 0.5 are one) and y at
    -0.25, 0, 0.25 (3 phases)."""
    dx, dy = np.meshgrid(np.arange(5) * 0.25 - 0.5, np.arange(3) * 0.25 - 0.25)
    return np.column_stack([dx.ravel(), dy.ravel()])


def test_harmonic_k_needs_2k_plus_1_distinct_phases_on_its_axis():
    kept, dropped = resolvable_harmonics(_reduced_grid(), 3, scale_fitted=False)
    assert kept == [[1], [1]]
    terms = {d["term"]: d["reason"] for d in dropped}
    assert set(terms) == {f"harmonic {k} on {a}" for k in (2, 3) for a in "xy"}
    assert "4 distinct sub-pixel phases" in terms["harmonic 2 on x"]
    assert "needs at least 5 distinct phases" in terms["harmonic 2 on x"]
    assert "3 distinct sub-pixel phases" in terms["harmonic 2 on y"]
    # with the scale fitted the linear term takes one more distinct position: y's 3 are too few
    kept, dropped = resolvable_harmonics(_reduced_grid(), 3, scale_fitted=True)
    assert kept == [[1], []]
    assert "4 distinct positions" in {d["term"]: d["reason"] for d in dropped}["harmonic 1 on y"]
    # the 0.1 px grid keeps all three; a 0.5 px step aliases every harmonic (2 phases)
    assert resolvable_harmonics(_grid(), 3, scale_fitted=True)[0] == [[1, 2, 3], [1, 2, 3]]
    half = np.column_stack([np.arange(9) * 0.5, np.arange(9) * 0.5])
    assert resolvable_harmonics(half, 3, scale_fitted=False)[0] == [[], []]


def test_reduced_grid_fit_is_determined_and_exact_on_analytic_data():
    """A first-harmonic S-curve on the reduced grid: the harmonics it cannot resolve are dropped,
    the rest is determined, so the offset and the S-curve come back exactly (they did not with
    all three harmonics: the offset was undetermined and lstsq's answer depended on the CPU)."""
    commanded = _reduced_grid()
    offset = np.array([100.37, 50.12])
    true = offset + commanded
    scurve = np.column_stack(
        [
            0.02 * np.sin(2 * np.pi * true[:, 0]) + 0.01 * np.cos(2 * np.pi * true[:, 0]),
            -0.015 * np.sin(2 * np.pi * true[:, 1]),
        ]
    )
    fit = fit_scurve(commanded, true + scurve, fixed_matrix=np.eye(2))
    assert len(fit.dropped_terms) == 4
    np.testing.assert_allclose(fit.offset_px, offset, atol=1e-9)
    np.testing.assert_allclose(fit.errors_px, scurve, atol=1e-9)


def test_an_error_above_a_pixel_or_not_finite_is_an_analysis_error():
    commanded = _grid()
    measured = 10.0 + commanded
    measured[7, 0] += 30.0  # a window on another star
    with pytest.raises(AnalysisError, match="S-curve error .* reaches"):
        fit_scurve(commanded, measured)
    measured[7, 0] = np.nan
    with pytest.raises(AnalysisError, match="not finite"):
        fit_scurve(commanded, measured)
