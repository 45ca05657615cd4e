"""Uncertainty budgets (results.json ``uncertainty``, docs/results.md) as report tables.

Tolerant like the rest of the report: a missing or malformed budget gives no table or a note.
"""

from __future__ import annotations

from typing import Any

from station.report.html import Note, Table
from station.report.numbers import dof, rounded_u, value_with_u
from station.report.signoff import as_float


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _list(value: Any) -> list[Any]:
    return value if isinstance(value, list) else []


def budget_table(budget: dict[str, Any]) -> Table:
    """One budget: a row per contribution, then u_c, U (k = 2) and its coverage."""
    unit = budget.get("unit", "")
    headers = ["contribution", "type", f"u_i [{unit}]", "sensitivity c_i", "input u(x_i)", "source"]
    rows = []
    for line in _list(budget.get("contributions")):
        c = _dict(line)
        u_in = as_float(c.get("input_uncertainty"))
        rows.append(
            [
                c.get("name"),
                c.get("type"),
                as_float(c.get("standard_uncertainty")),
                as_float(c.get("sensitivity")),
                f"{u_in:.4g} {c.get('input_unit', '')}" if u_in is not None else "—",
                c.get("source"),
            ]
        )
    nu = as_float(budget.get("effective_dof"))
    k_95 = as_float(budget.get("k_95"))
    u_c = as_float(budget.get("combined_standard_uncertainty"))
    rows.append(["combined standard uncertainty u_c", "", u_c, "", "", ""])
    coverage = as_float(budget.get("coverage_probability"))
    rows.append(
        [
            f"expanded uncertainty U (k = {as_float(budget.get('coverage_factor')) or 2:g})",
            "",
            as_float(budget.get("expanded_uncertainty")),
            "",
            "",
            f"coverage {coverage * 100:.2f} %" if coverage is not None else "—",
        ]
    )
    rows.append(
        [
            "effective degrees of freedom (Welch-Satterthwaite)",
            "",
            dof(nu),
            "",
            "",
            f"k for 95.45 %: {k_95:.3f}" if k_95 is not None else "—",
        ]
    )
    shown = value_with_u(budget.get("value"), budget.get("expanded_uncertainty"), unit)
    caption = f"uncertainty budget: {budget.get('quantity')} = {shown} (k = 2)"
    return Table(headers, rows, caption)


def summary_table(budgets: dict[str, Any], caption: str) -> Table:
    """One row per quantity: value ± U (k = 2), u_c, degrees of freedom, coverage."""
    headers = ["quantity", "value ± U (k = 2)", "u_c", "effective dof", "coverage"]
    rows = []
    for name, raw in budgets.items():
        b = _dict(raw)
        coverage = as_float(b.get("coverage_probability"))
        rows.append(
            [
                name,
                value_with_u(
                    b.get("value"), b.get("expanded_uncertainty"), str(b.get("unit") or "")
                ),
                rounded_u(b.get("combined_standard_uncertainty")),
                dof(b.get("effective_dof")),
                f"{coverage * 100:.2f} %" if coverage is not None else "—",
            ]
        )
    return Table(headers, rows, caption)


def equipment_table(equipment: dict[str, Any]) -> Table | None:
    devices = _list(equipment.get("devices"))
    if not devices:
        return None
    keys = ("device", "identity", "serial_number", "calibration_date")
    rows = [[_dict(d).get(k) for k in keys] for d in devices]
    headers = ["device", "identity (reported at run start)", "serial number", "calibration date"]
    return Table(headers, rows, "equipment and traceability")


def budget_blocks(
    uncertainty: Any, algorithm: str | None = None, detailed: tuple[str, ...] = ()
) -> list[Table | Note]:
    """Tables of a results section's ``uncertainty``: a summary, the full budget of each
    quantity in `detailed` (all if empty), the equipment and the warnings. `algorithm`: the
    S-curve algorithm whose budgets to show (``uncertainty.algorithms.<name>``)."""
    unc = _dict(uncertainty)
    if not unc:
        return [Note("no uncertainty budget in this results section", "warn")]
    budgets = _dict(unc.get("budgets"))
    if algorithm is not None:
        budgets = _dict(_dict(unc.get("algorithms")).get(algorithm))
    blocks: list[Table | Note] = []
    if budgets:
        label = f" ({algorithm})" if algorithm else ""
        blocks.append(summary_table(budgets, f"uncertainty{label}: {unc.get('method', '')}"))
        blocks += [
            budget_table(_dict(b))
            for name, b in budgets.items()
            if not detailed or name in detailed
        ]
    equipment = equipment_table(_dict(unc.get("equipment")))
    if equipment is not None:
        blocks.append(equipment)
    warnings = [str(w) for w in _list(unc.get("warnings"))]
    if warnings:
        blocks.append(Note("uncertainty budget incomplete: " + "; ".join(warnings), "warn"))
    return blocks
