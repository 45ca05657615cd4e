"""Certificate number formatting (GUM 7.2.6): U to two significant digits, the value to the
same decimal place; degrees of freedom as whole numbers or "> 1000"."""

from __future__ import annotations

import math

import pytest

from station.report.numbers import DASH, dof, exceeds, plain, rounded_u, value_with_u


@pytest.mark.parametrize(
    ("value", "u", "unit", "text"),
    [
        (0.00338419, 0.0107, "px", "0.003 ± 0.011 px"),
        (1234.5678, 0.0123, "mm", "1234.568 ± 0.012 mm"),
        (51.49920675, 0.00137394, "mm", "51.4992 ± 0.0014 mm"),
        (1170.6726762, 1.1531164, "px", "1170.7 ± 1.2 px"),
        (0.5, 0.0996, "", "0.50 ± 0.10"),  # U rounds up into a new digit
        (1234.5, 123.0, "s", "1230 ± 120 s"),  # U above 10: the value to tens
        (-0.0004, 0.0107, "px", "0.000 ± 0.011 px"),  # no "-0.000"
        (2.090074850e-05, 1.7314e-06, "", "(2.09 ± 0.17) × 10⁻⁵"),
        (7.40055e-11, 1.849664e-10, "mm⁻⁶", "(0.7 ± 1.8) × 10⁻¹⁰ mm⁻⁶"),
        (6.2e6, 3.1e4, "", "(6.200 ± 0.031) × 10⁶"),
    ],
)
def test_value_with_u_rounds_as_gum_7_2_6(value, u, unit, text):
    assert value_with_u(value, u, unit) == text


def test_missing_or_zero_uncertainty_prints_the_value_alone():
    assert value_with_u(0.0123456, None, "px") == "0.01235 px"
    assert value_with_u(0.0123456, 0.0, "px") == "0.01235 px"
    assert value_with_u(None, 0.1) == value_with_u(math.nan, 0.1) == DASH
    assert value_with_u(True, 0.1) == DASH


def test_rounded_u_and_plain():
    assert rounded_u(0.0107) == "0.011"
    assert rounded_u(None) == DASH
    assert plain(51.49920675, "mm") == "51.50 mm"
    assert plain(3) == "3" and plain(0.0) == "0" and plain(False) == "no"
    assert plain(3.2669e-07, "rad") == "3.267 × 10⁻⁷ rad"
    assert plain(math.inf) == DASH


@pytest.mark.parametrize(
    ("nu", "text"),
    [(728.036, "728"), (6.20406e06, "> 1000"), (1000.0, "1000"), (math.inf, "> 1000"),
     (None, "> 1000"), ("x", DASH), (3, "3")],
)  # fmt: skip
def test_degrees_of_freedom(nu, text):
    assert dof(nu) == text


def test_exceeds():
    assert exceeds(0.0034, 0.0107) and exceeds(-0.001, 0.002)
    assert not exceeds(51.5, 0.0014) and not exceeds(None, 1.0)
