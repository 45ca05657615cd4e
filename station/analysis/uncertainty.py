"""Uncertainty budgets after the GUM (JCGM 100): contributions, combined and expanded uncertainty.

A budget lists the contributions to one result. Each contribution carries its standard
uncertainty *in the result's unit* (``u_i = |c_i| u(x_i)``, with the sensitivity coefficient
``c_i`` and the input's standard uncertainty ``u(x_i)`` kept beside it where they apply), its
type (``A``: evaluated from the data; ``B``: from a stated specification) and its source.

- Combined standard uncertainty: ``u_c = sqrt(sum_ij u_i r_ij u_j)`` (root sum of squares when
  the correlation matrix ``r`` is the identity, the default).
- Effective degrees of freedom (Welch-Satterthwaite, GUM G.4.1):
  ``nu_eff = u_c^4 / sum(u_i^4 / nu_i)``; a type-B contribution taken as exactly known has
  ``nu_i = inf``.
- Expanded uncertainty ``U = k u_c`` with ``k = 2``. Its coverage probability is that of a normal
  distribution (95.45 %) when ``nu_eff`` is infinite, otherwise that of Student's t with
  ``nu_eff`` degrees of freedom; ``k_95`` is the factor that would give 95.45 % (GUM G.3).

A specification that was not stated (``None``) enters as ``u_i = 0`` with ``stated = False``
and a warning in the budget: the budget says so instead of silently leaving it out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy import stats

from station.errors import AnalysisError

COVERAGE_FACTOR = 2.0
NORMAL_COVERAGE_K2 = float(stats.norm.cdf(2.0) - stats.norm.cdf(-2.0))  # 0.9545


@dataclass(frozen=True)
class Contribution:
    """One line of a budget. `standard_uncertainty` in the result's unit (>= 0); `sensitivity`
    (result unit per input unit) and `input_uncertainty` (in `input_unit`) where they apply;
    `dof`: degrees of freedom of the input (inf: exactly known)."""

    name: str
    type: Literal["A", "B"]
    standard_uncertainty: float
    source: str
    sensitivity: float | None = None
    input_uncertainty: float | None = None
    input_unit: str = ""
    dof: float = math.inf
    stated: bool = True

    def __post_init__(self) -> None:
        if self.type not in ("A", "B"):
            raise AnalysisError(f"contribution {self.name!r}: type must be 'A' or 'B'")
        if not (self.standard_uncertainty >= 0 and math.isfinite(self.standard_uncertainty)):
            raise AnalysisError(
                f"contribution {self.name!r}: standard uncertainty must be finite and >= 0, "
                f"got {self.standard_uncertainty}"
            )
        if not self.dof > 0:
            raise AnalysisError(f"contribution {self.name!r}: dof must be > 0, got {self.dof}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form of the line.

        Returns
        -------
        dict
            The fields by name; ``dof`` None for an exactly known input (inf).
        """
        return {
            "name": self.name,
            "type": self.type,
            "standard_uncertainty": self.standard_uncertainty,
            "sensitivity": self.sensitivity,
            "input_uncertainty": self.input_uncertainty,
            "input_unit": self.input_unit,
            "dof": None if math.isinf(self.dof) else self.dof,
            "stated": self.stated,
            "source": self.source,
        }


def propagated(
    name: str,
    type_: Literal["A", "B"],
    input_uncertainty: float | None,
    sensitivity: float,
    input_unit: str,
    source: str,
    dof: float = math.inf,
) -> Contribution:
    """Contribution ``|sensitivity| * input_uncertainty``; an input that is None was not stated
    (u = 0, ``stated=False``).

    Parameters
    ----------
    name : str
        The contribution.
    type_ : {"A", "B"}
        GUM type of the evaluation.
    input_uncertainty : float or None
        Standard uncertainty of the input (in `input_unit`); None: not stated.
    sensitivity : float
        Sensitivity coefficient (result unit per input unit).
    input_unit : str
        Unit of the input.
    source : str
        Where the input comes from (for a None input: why it is missing).
    dof : float
        Degrees of freedom of the input (inf: exactly known).

    Returns
    -------
    Contribution
        ``u = |sensitivity| * input_uncertainty`` in the result's unit (0 and ``stated=False``
        for a None input).
    """
    if input_uncertainty is None:
        return Contribution(
            name, type_, 0.0, f"not stated: {source}", sensitivity, None, input_unit, dof, False
        )
    u = abs(float(sensitivity)) * float(input_uncertainty)
    return Contribution(
        name, type_, u, source, float(sensitivity), float(input_uncertainty), input_unit, dof
    )


@dataclass(frozen=True)
class Budget:
    """Budget of one result `quantity` = `value` `unit`. `correlation`: matrix [n, n] between
    the contributions (identity if None)."""

    quantity: str
    unit: str
    value: float
    contributions: tuple[Contribution, ...]
    correlation: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.contributions)
        if self.correlation is not None:
            r = np.asarray(self.correlation, dtype=float)
            if r.shape != (n, n) or not np.allclose(r, r.T) or not np.allclose(np.diag(r), 1):
                raise AnalysisError(
                    f"budget {self.quantity!r}: correlation must be a symmetric {n} x {n} "
                    "matrix with ones on the diagonal"
                )

    @property
    def u(self) -> np.ndarray:
        return np.array([c.standard_uncertainty for c in self.contributions], dtype=float)

    @property
    def combined(self) -> float:
        """Combined standard uncertainty u_c (result unit)."""
        u = self.u
        if self.correlation is None:
            return float(np.sqrt(np.sum(u**2)))
        return float(np.sqrt(max(u @ np.asarray(self.correlation, dtype=float) @ u, 0.0)))

    @property
    def effective_dof(self) -> float:
        """Welch-Satterthwaite effective degrees of freedom (inf if every input is exact)."""
        uc = self.combined
        denom = sum(c.standard_uncertainty**4 / c.dof for c in self.contributions)
        return math.inf if denom == 0 or uc == 0 else uc**4 / denom

    @property
    def expanded(self) -> float:
        """Expanded uncertainty U = k u_c, k = 2."""
        return COVERAGE_FACTOR * self.combined

    @property
    def coverage_probability(self) -> float:
        """Coverage of +-U: normal (0.9545) or Student's t with nu_eff degrees of freedom."""
        nu = self.effective_dof
        if math.isinf(nu):
            return NORMAL_COVERAGE_K2
        return float(stats.t.cdf(COVERAGE_FACTOR, nu) - stats.t.cdf(-COVERAGE_FACTOR, nu))

    @property
    def k_95(self) -> float:
        """Coverage factor that gives 95.45 % with nu_eff degrees of freedom (2 if infinite)."""
        nu = self.effective_dof
        if math.isinf(nu):
            return COVERAGE_FACTOR
        return float(stats.t.ppf(0.5 + NORMAL_COVERAGE_K2 / 2, nu))

    def warnings(self) -> list[str]:
        """One line per contribution whose input was not stated or not recorded.

        Returns
        -------
        list of str
            ``"name: source (counted as 0)"`` per such contribution; empty if all were stated.
        """
        return [f"{c.name}: {c.source} (counted as 0)" for c in self.contributions if not c.stated]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form of the budget, with its combined and expanded uncertainty.

        Returns
        -------
        dict
            ``quantity``, ``unit``, ``value``, ``contributions``, ``correlation`` (None: identity),
            ``combined_standard_uncertainty`` and ``expanded_uncertainty`` (in `unit`),
            ``effective_dof`` (None: infinite), ``coverage_factor``, ``coverage_probability``,
            ``k_95`` and ``warnings``.
        """
        nu = self.effective_dof
        return {
            "quantity": self.quantity,
            "unit": self.unit,
            "value": self.value,
            "contributions": [c.to_dict() for c in self.contributions],
            "correlation": None
            if self.correlation is None
            else np.asarray(self.correlation).tolist(),
            "combined_standard_uncertainty": self.combined,
            "effective_dof": None if math.isinf(nu) else nu,
            "coverage_factor": COVERAGE_FACTOR,
            "expanded_uncertainty": self.expanded,
            "coverage_probability": self.coverage_probability,
            "k_95": self.k_95,
            "warnings": self.warnings(),
        }


def rms_uncertainty_from_noise(rms: float, noise_sigma: float, n: int) -> float:
    """Standard uncertainty of an RMS ``sqrt(mean e_i^2)`` over `n` values when each e_i carries
    an independent error of standard deviation `noise_sigma`: the scatter ``sigma / sqrt(n)``
    (``d rms = sum e_i d e_i / (n rms)``) and the upward bias ``sigma^2 / (2 rms)`` in
    quadrature, capped at `noise_sigma` (the RMS cannot be more uncertain than one value).

    Parameters
    ----------
    rms : float
        The RMS (any unit).
    noise_sigma : float
        Standard deviation of each value's error (same unit).
    n : int
        Number of values (>= 1).

    Returns
    -------
    float
        The standard uncertainty (unit of `rms`).

    Raises
    ------
    AnalysisError
        ``n < 1``.
    """
    if n < 1:
        raise AnalysisError(f"need at least one value for an RMS, got {n}")
    sigma = float(noise_sigma)
    bias = sigma**2 / (2.0 * rms) if rms > 0 else sigma
    return float(min(math.hypot(sigma / math.sqrt(n), bias), sigma))


def std_uncertainty(std: float, dof: float) -> float:
    """Standard uncertainty of a sample standard deviation with `dof` degrees of freedom
    (normal data): ``s / sqrt(2 dof)``.

    Parameters
    ----------
    std : float
        The sample standard deviation (any unit).
    dof : float
        Its degrees of freedom (> 0).

    Returns
    -------
    float
        ``std / sqrt(2 dof)`` (unit of `std`).

    Raises
    ------
    AnalysisError
        ``dof <= 0``.
    """
    if not dof > 0:
        raise AnalysisError(f"a standard deviation needs dof > 0, got {dof}")
    return float(std / math.sqrt(2.0 * dof))


def budgets_dict(budgets: Sequence[Budget]) -> dict[str, dict[str, Any]]:
    """JSON-ready {quantity: budget dict}.

    Parameters
    ----------
    budgets : sequence of Budget
        The budgets (one per quantity).

    Returns
    -------
    dict of str to dict
        `Budget.to_dict` of each, keyed by its quantity.
    """
    return {b.quantity: b.to_dict() for b in budgets}
