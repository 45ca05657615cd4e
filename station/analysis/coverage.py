"""Coverage of stated uncertainties over Monte-Carlo trials (GUM Supplement 1, JCGM 101).

For each trial of a study the truth is known, so the error ``estimate - truth`` can be compared
with the stated standard uncertainty ``u`` and the expanded uncertainty ``U = k u``. A stated
uncertainty is honest when the fraction of trials whose truth lies within it matches its coverage
probability (68.27 % for 1 sigma, 95.45 % for k = 2 under a normal distribution). The fractions
carry a Clopper-Pearson (exact binomial) confidence interval, so a study of n trials can say
whether a miss is significant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

ONE_SIGMA_PROBABILITY = float(stats.norm.cdf(1.0) - stats.norm.cdf(-1.0))  # 0.6827


@dataclass(frozen=True)
class Quantity:
    """One scored scalar of a trial: estimate - truth and its stated standard uncertainty.

    ``truth = "run"``: `error` is the estimate minus the truth the run itself records. ``truth =
    "study mean"``: the run records no truth for it (its truth-scored figure is the estimate
    itself); `value` is the estimate and `summarize` scores it against the mean of the values
    over the study's trials (the population value; `error` is then None in the trial file)."""

    name: str
    unit: str
    error: float | None
    sigma: float
    value: float | None = None
    truth: str = "run"


def coverage_probability(k: float) -> float:
    """Probability that a normal error lies within +-k standard deviations.

    Parameters
    ----------
    k : float
        Coverage factor (standard deviations).

    Returns
    -------
    float
        ``P(|z| <= k)`` for a standard normal z (0.9545 for k = 2).
    """
    return float(stats.norm.cdf(k) - stats.norm.cdf(-k))


def binomial_interval(hits: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a binomial proportion ``hits / n``.

    Parameters
    ----------
    hits, n : int
        Successes and trials.
    confidence : float
        Two-sided confidence level of the interval.

    Returns
    -------
    (float, float)
        Lower and upper bound of the proportion in [0, 1]; (nan, nan) for ``n <= 0``.
    """
    if n <= 0:
        return (float("nan"), float("nan"))
    alpha = 1.0 - confidence
    lower = 0.0 if hits == 0 else float(stats.beta.ppf(alpha / 2, hits, n - hits + 1))
    upper = 1.0 if hits == n else float(stats.beta.ppf(1 - alpha / 2, hits + 1, n - hits))
    return (lower, upper)


@dataclass(frozen=True)
class Coverage:
    """Coverage of one scalar quantity over the trials where it was estimated."""

    name: str
    unit: str
    trials: int
    bias: float  # mean error, unit of the quantity
    spread: float  # standard deviation of the error (ddof=1)
    mean_sigma: float  # mean stated standard uncertainty
    z_rms: float  # RMS of error / sigma (1 for honest sigmas)
    within_1_sigma: float
    within_1_sigma_ci: tuple[float, float]
    within_u: float  # within U = k sigma
    within_u_ci: tuple[float, float]
    k: float
    probability_u: float  # nominal coverage probability of U under a normal distribution

    def to_dict(self) -> dict:
        """JSON-ready form (keys as the study report reads them).

        Returns
        -------
        dict
            The fields by name (errors and sigmas in `unit`; fractions in [0, 1] with their 95 %
            intervals as lists; ``nominal_1_sigma`` and ``nominal_U`` the normal probabilities).
        """
        return {
            "name": self.name,
            "unit": self.unit,
            "trials": self.trials,
            "bias": self.bias,
            "spread": self.spread,
            "mean_sigma": self.mean_sigma,
            "z_rms": self.z_rms,
            "within_1_sigma": self.within_1_sigma,
            "within_1_sigma_ci95": list(self.within_1_sigma_ci),
            "nominal_1_sigma": ONE_SIGMA_PROBABILITY,
            "within_U": self.within_u,
            "within_U_ci95": list(self.within_u_ci),
            "k": self.k,
            "nominal_U": self.probability_u,
        }


def scalar_coverage(
    name: str, unit: str, errors: np.ndarray, sigmas: np.ndarray, k: float = 2.0
) -> Coverage:
    """Coverage of ``sigmas`` (stated standard uncertainties) for ``errors`` (estimate - truth);
    trials with a non-finite error or sigma, or sigma <= 0, are left out.

    Parameters
    ----------
    name, unit : str
        The quantity and the unit of its errors and sigmas.
    errors, sigmas : array [n]
        Per trial: estimate - truth and the stated standard uncertainty (same unit).
    k : float
        Coverage factor of the expanded uncertainty ``U = k u``.

    Returns
    -------
    Coverage
        Bias, spread, mean sigma, RMS of ``error / sigma``, the fractions within 1 sigma and
        within U with Clopper-Pearson intervals; all nan (0 trials) if no trial is usable.
    """
    errors = np.asarray(errors, float)
    sigmas = np.asarray(sigmas, float)
    keep = np.isfinite(errors) & np.isfinite(sigmas) & (sigmas > 0)
    e, s = errors[keep], sigmas[keep]
    n = int(e.size)
    if n == 0:
        nan = float("nan")
        return Coverage(name, unit, 0, nan, nan, nan, nan, nan, (nan, nan), nan, (nan, nan), k, nan)
    z = np.abs(e / s)
    hits_1 = int(np.sum(z <= 1.0))
    hits_u = int(np.sum(z <= k))
    return Coverage(
        name=name,
        unit=unit,
        trials=n,
        bias=float(e.mean()),
        spread=float(e.std(ddof=1)) if n > 1 else float("nan"),
        mean_sigma=float(s.mean()),
        z_rms=float(np.sqrt(np.mean((e / s) ** 2))),
        within_1_sigma=hits_1 / n,
        within_1_sigma_ci=binomial_interval(hits_1, n),
        within_u=hits_u / n,
        within_u_ci=binomial_interval(hits_u, n),
        k=k,
        probability_u=coverage_probability(k),
    )


def region_coverage(
    name: str, errors: np.ndarray, sigmas: np.ndarray, probability: float
) -> dict[str, float | int | list[float]]:
    """Coverage of the 2-D region ``sum((e / sigma)^2) <= chi2_2(probability)`` for errors and
    sigmas ``[n, 2]`` (independent coordinates): the fraction of trials whose truth lies inside
    the stated ellipse of that probability.

    Parameters
    ----------
    name : str
        The quantity (e.g. a principal point).
    errors, sigmas : array [n, 2]
        Per trial: estimate - truth and the stated standard uncertainty of each coordinate (same
        unit); trials with a non-finite value or a sigma <= 0 are left out.
    probability : float
        Probability of the stated ellipse (e.g. 0.95).

    Returns
    -------
    dict
        ``name``, ``trials``, ``nominal`` (`probability`), ``within`` (fraction; nan for 0 trials)
        and ``ci95`` (its Clopper-Pearson interval).
    """
    errors = np.asarray(errors, float).reshape(-1, 2)
    sigmas = np.asarray(sigmas, float).reshape(-1, 2)
    keep = np.all(np.isfinite(errors) & np.isfinite(sigmas) & (sigmas > 0), axis=1)
    d2 = np.sum((errors[keep] / sigmas[keep]) ** 2, axis=1)
    n = int(d2.size)
    hits = int(np.sum(d2 <= stats.chi2.ppf(probability, 2)))
    return {
        "name": name,
        "trials": n,
        "nominal": probability,
        "within": hits / n if n else float("nan"),
        "ci95": list(binomial_interval(hits, n)),
    }
