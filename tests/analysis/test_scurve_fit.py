"""S-curve fit: recovers a rotated/scaled linear part without absorbing the periodic error."""

import numpy as np
import pytest

from station.analysis.scurve import error_stats, fit_scurve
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
