"""Phase S-curve from repeated visits: node means, their standard errors, the debiased RMS and
the split of the visit scatter into stage and noise (synthetic errors, fixed seed)."""

import numpy as np
import pytest

from station.analysis.scurve import phase_scurve, scatter_budget
from station.errors import AnalysisError

M, V, STAGE = 100, 16, 0.006


def _visits(seed=5):
    rng = np.random.default_rng(seed)
    node = np.repeat(np.arange(M), V)
    phase = np.column_stack([(node % 10 + 0.5) / 10 - 0.5, (node // 10 + 0.5) / 10 - 0.5])
    curve = 0.002 * np.sin(2 * np.pi * phase)
    errors = curve + rng.normal(0, STAGE, (M * V, 2))
    return node, phase, curve, errors


def test_nodes_average_their_visits_and_state_their_uncertainty():
    node, phase, curve, errors = _visits()
    order = np.random.default_rng(1).permutation(len(node))  # visit order does not matter
    result = phase_scurve(node[order], phase[order], errors[order])
    assert np.all(result.visits == V)
    np.testing.assert_allclose(result.phase_px, phase[::V])
    np.testing.assert_allclose(result.errors_px, errors.reshape(M, V, 2).mean(axis=1))
    sigma = STAGE / np.sqrt(V)
    chi2 = np.sum((result.errors_px - curve[::V]) ** 2, axis=0) / sigma**2
    assert np.all(np.abs(chi2 / M - 1) < 4 * np.sqrt(2 / M))
    assert np.median(result.sigma_px) == pytest.approx(sigma, rel=4 * np.sqrt(1 / (2 * (V - 1))))
    assert result.visit_scatter_dof == M * (V - 1)
    assert np.all(np.abs(result.visit_scatter_px / STAGE - 1) < 4 / np.sqrt(2 * M * (V - 1)))
    # raw RMS carries the nodes' own variance; the debiased one is the curve's (0.002 / sqrt 2)
    true_rms = 0.002 / np.sqrt(2)
    sd_sq = np.sqrt(2 * sigma**4 / M + 4 * sigma**2 * true_rms**2 / M)
    assert np.all(result.rms_px**2 > true_rms**2)
    assert np.all(np.abs(result.rms_debiased_px**2 - true_rms**2) < 4 * sd_sq)


def test_scatter_budget_tells_the_stated_stage_from_a_worse_one():
    node, phase, _, errors = _visits()
    curve = phase_scurve(node, phase, errors)
    budget = scatter_budget(curve, STAGE, np.zeros(2))
    assert budget["stage_consistent"] is True
    assert budget["stage_fraction"] == pytest.approx([1.0, 1.0], abs=0.05)
    worse = scatter_budget(curve, STAGE / 2, np.zeros(2))
    assert worse["stage_consistent"] is False
    assert worse["unexplained_px"] == pytest.approx([STAGE * np.sqrt(3) / 2] * 2, rel=0.05)
    unstated = scatter_budget(curve, None, np.zeros(2))
    assert unstated["stage_consistent"] is None and unstated["stage_fraction"] is None
    assert unstated["stage_measured_px"] == pytest.approx(curve.visit_scatter_px.tolist())


def test_a_node_seen_once_is_refused():
    with pytest.raises(AnalysisError, match="at least 2 visits"):
        phase_scurve(np.array([0, 0, 1]), np.zeros((3, 2)), np.zeros((3, 2)))
