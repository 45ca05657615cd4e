"""GUM budgets against hand-computed values (JCGM 100)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from station.analysis.uncertainty import (
    Budget,
    Contribution,
    propagated,
    rms_uncertainty_from_noise,
    std_uncertainty,
)
from station.errors import AnalysisError


def test_root_sum_of_squares_and_expanded_uncertainty():
    # 3-4-12: u_c = 13 exactly; all inputs exact -> normal coverage of k = 2
    budget = Budget(
        "length_mm",
        "mm",
        10.0,
        (
            Contribution("a", "A", 3.0, "data"),
            Contribution("b", "B", 4.0, "spec"),
            Contribution("c", "B", 12.0, "spec"),
        ),
    )
    assert budget.combined == pytest.approx(13.0)
    assert budget.expanded == pytest.approx(26.0)
    assert math.isinf(budget.effective_dof)
    assert budget.coverage_probability == pytest.approx(0.9545, abs=1e-4)
    assert budget.k_95 == 2.0
    d = budget.to_dict()
    assert d["combined_standard_uncertainty"] == pytest.approx(13.0)
    assert d["effective_dof"] is None and d["warnings"] == []


def test_propagated_contribution_uses_the_sensitivity():
    # a stage angular error of 2 urad at f = 51.5 mm and 6.59 um pixels: f r / pitch px
    c = propagated("stage", "B", 2.0, 51.5e-3 / 6.59e-6 * 1e-6, "urad", "[stage] spec")
    assert c.standard_uncertainty == pytest.approx(2.0 * 51.5 / 6.59 * 1e-3)
    assert c.stated and c.input_uncertainty == 2.0
    negative = propagated("x", "B", 1.5, -2.0, "um", "spec")
    assert negative.standard_uncertainty == pytest.approx(3.0)


def test_not_stated_input_counts_zero_and_warns():
    missing = propagated("collimation", "B", None, 10.0, "arcsec", "[collimator] spec")
    assert missing.standard_uncertainty == 0.0 and not missing.stated
    budget = Budget("f", "mm", 1.0, (Contribution("a", "A", 0.5, "data"), missing))
    assert budget.combined == pytest.approx(0.5)
    assert budget.warnings() == ["collimation: not stated: [collimator] spec (counted as 0)"]


def test_welch_satterthwaite_and_student_coverage():
    # u1 = 1 (nu 4), u2 = 1 (exact): u_c^4 = 4, sum u^4/nu = 1/4 -> nu_eff = 16
    budget = Budget(
        "q",
        "px",
        0.0,
        (Contribution("a", "A", 1.0, "4 repeats", dof=4.0), Contribution("b", "B", 1.0, "spec")),
    )
    assert budget.effective_dof == pytest.approx(16.0)
    # t distribution, 16 dof: P(|t| <= 2) = 1 - 2 x 0.03139; k for 95.45 %: 2.17 (GUM table G.2)
    assert budget.coverage_probability == pytest.approx(1 - 2 * 0.03139, abs=2e-5)
    assert budget.k_95 == pytest.approx(2.17, abs=5e-3)


def test_correlated_contributions():
    # fully correlated: u_c = u1 + u2; anti-correlated: |u1 - u2|
    lines = (Contribution("a", "B", 3.0, "s"), Contribution("b", "B", 1.0, "s"))
    plus = Budget("q", "mm", 0.0, lines, correlation=np.array([[1.0, 1.0], [1.0, 1.0]]))
    minus = Budget("q", "mm", 0.0, lines, correlation=np.array([[1.0, -1.0], [-1.0, 1.0]]))
    assert plus.combined == pytest.approx(4.0)
    assert minus.combined == pytest.approx(2.0)
    with pytest.raises(AnalysisError):
        Budget("q", "mm", 0.0, lines, correlation=np.eye(3))


def test_invalid_contributions_are_refused():
    with pytest.raises(AnalysisError):
        Contribution("a", "C", 1.0, "s")  # type: ignore[arg-type]
    with pytest.raises(AnalysisError):
        Contribution("a", "A", -1.0, "s")
    with pytest.raises(AnalysisError):
        Contribution("a", "A", float("nan"), "s")


def test_rms_and_std_uncertainty_formulas():
    # RMS 0.04 px over 100 positions, 0.01 px noise: hypot(0.001, 0.00125)
    assert rms_uncertainty_from_noise(0.04, 0.01, 100) == pytest.approx(math.hypot(1e-3, 1.25e-3))
    # never more than one value's noise
    assert rms_uncertainty_from_noise(1e-6, 0.01, 4) == pytest.approx(0.01)
    # s / sqrt(2 nu): 0.1 px with 50 dof -> 0.01
    assert std_uncertainty(0.1, 50) == pytest.approx(0.01)


def test_rms_uncertainty_matches_simulated_scatter():
    rng = np.random.default_rng(7)
    n, sigma = 200, 0.01
    truth = 0.04 * np.sin(np.linspace(0, 2 * np.pi, n, endpoint=False)) * np.sqrt(2)
    rms = [np.sqrt(np.mean((truth + rng.normal(0, sigma, n)) ** 2)) for _ in range(400)]
    predicted = rms_uncertainty_from_noise(0.04, sigma, n)
    # the RMS error (scatter and bias about the noise-free 0.04) is within 25 % of the formula
    # (400 trials: the sample RMS of the error is known to ~4 % at 1 sigma)
    observed = np.sqrt(np.mean((np.array(rms) - 0.04) ** 2))
    assert 0.75 < observed / predicted < 1.25
