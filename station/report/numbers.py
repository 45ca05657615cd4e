"""Numbers as a certificate prints them (display only: results.json keeps full precision).

A value with an expanded uncertainty U (k = 2) is printed as ``value ± U unit`` with U rounded to
two significant digits and the value rounded to the same decimal place (GUM, JCGM 100:2008,
7.2.6). Very small or very large numbers share one power of ten: ``(2.09 ± 0.17) × 10⁻⁵``.
Degrees of freedom are whole numbers, or ``> 1000``.
"""

from __future__ import annotations

import math
from typing import Any

DASH = "—"
U_DIGITS = 2  # significant digits of an uncertainty (GUM 7.2.6)
PLAIN_DIGITS = 4  # significant digits of a number printed without an uncertainty
DOF_MAX = 1000  # degrees of freedom above this print as "> 1000"
SCI_SMALL = 1e-4  # magnitudes below this, or at/above SCI_LARGE, share a power of ten
SCI_LARGE = 1e6
_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def finite(value: Any) -> float | None:
    """`value` as a finite float, else None (bools, text and None are not numbers here)."""
    if isinstance(value, bool) or value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _power_of_ten(exponent: int) -> str:
    return "10" + str(exponent).translate(_SUPERSCRIPT)


def _decimals_of(u: float) -> int:
    """Decimal place (digits after the point; negative: tens, hundreds) of `u` at 2 digits."""
    decimals = U_DIGITS - 1 - math.floor(math.log10(u))
    # rounding can carry into a new digit (0.0996 -> 0.10): one place fewer then
    if round(u, decimals) >= 10 ** (U_DIGITS - decimals):
        decimals -= 1
    return decimals


def _fixed(value: float, decimals: int) -> str:
    rounded = round(value, decimals)
    if rounded == 0:
        rounded = 0.0  # no "-0.000"
    return f"{rounded:.{max(decimals, 0)}f}"


def value_with_u(value: Any, u: Any, unit: str = "") -> str:
    """``"value ± U unit"`` (GUM 7.2.6 rounding); `value` alone when U is missing or zero."""
    v, big_u = finite(value), finite(u)
    if v is None:
        return DASH
    if big_u is None or big_u <= 0:
        return plain(v, unit)
    suffix = f" {unit}" if unit else ""
    scale = max(abs(v), big_u)
    if scale < SCI_SMALL or scale >= SCI_LARGE:
        exponent = math.floor(math.log10(scale))
        factor = 10.0**exponent
        inner = value_with_u(v / factor, big_u / factor)
        return f"({inner}) × {_power_of_ten(exponent)}{suffix}"
    decimals = _decimals_of(big_u)
    return f"{_fixed(v, decimals)} ± {_fixed(big_u, decimals)}{suffix}"


def rounded_u(u: Any) -> str:
    """U alone, to two significant digits."""
    big_u = finite(u)
    if big_u is None or big_u <= 0:
        return DASH
    if big_u < SCI_SMALL or big_u >= SCI_LARGE:
        return f"{big_u:.{U_DIGITS - 1}e}"
    return _fixed(big_u, _decimals_of(big_u))


def plain(value: Any, unit: str = "", digits: int = PLAIN_DIGITS) -> str:
    """A number without an uncertainty: `digits` significant digits, integers as they are."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value}{' ' + unit if unit else ''}"
    v = finite(value)
    if v is None:
        return DASH
    suffix = f" {unit}" if unit else ""
    if v == 0:
        return f"0{suffix}"
    if abs(v) < SCI_SMALL or abs(v) >= SCI_LARGE:
        mantissa, exponent = f"{v:.{digits - 1}e}".split("e")
        return f"{mantissa} × {_power_of_ten(int(exponent))}{suffix}"
    decimals = max(digits - 1 - math.floor(math.log10(abs(v))), 0)
    return f"{_fixed(v, decimals)}{suffix}"


def dof(nu: Any) -> str:
    """Effective degrees of freedom: a whole number, or ``> 1000`` (also for infinite)."""
    if isinstance(nu, float) and math.isinf(nu) and nu > 0:
        return f"> {DOF_MAX}"
    n = finite(nu)
    if n is None:
        return f"> {DOF_MAX}" if nu is None else DASH
    return f"> {DOF_MAX}" if n > DOF_MAX else str(int(round(n)))


def exceeds(value: Any, u: Any) -> bool:
    """Whether U is larger than the magnitude of the value it qualifies."""
    v, big_u = finite(value), finite(u)
    return v is not None and big_u is not None and big_u > abs(v)
