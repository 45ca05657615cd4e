"""Budget dicts (results.json ``uncertainty``) as report tables."""

from __future__ import annotations

from station.analysis.uncertainty import Budget, Contribution, propagated
from station.report.budget import budget_blocks, budget_table
from station.report.html import Note, Table


def _budget() -> dict:
    lines = (
        Contribution("centroid noise", "A", 3e-4, "data", dof=10.0),
        propagated("stage repeatability", "B", None, 5e-4, "urad", "[stage] repeatability_urad"),
    )
    return Budget("focal_mm", "mm", 51.5, lines).to_dict()


def test_budget_table_lists_contributions_then_uc_and_u():
    table = budget_table(_budget())
    names = [row[0] for row in table.rows]
    assert names[:2] == ["centroid noise", "stage repeatability"]
    assert table.rows[2][2] == 3e-4  # u_c
    assert table.rows[3][0] == "expanded uncertainty U (k = 2)" and table.rows[3][2] == 6e-4
    assert "coverage" in table.rows[3][5]
    assert table.rows[4][2] == "10"  # nu_eff = u_c^4 / (u^4 / 10), a whole number
    assert "51.50000 ± 0.00060 mm" in table.caption  # GUM 7.2.6: U to 2 digits, value alike


def test_budget_blocks_summary_details_equipment_and_warnings():
    budget = _budget()
    uncertainty = {
        "method": "GUM",
        "budgets": {"focal_mm": budget},
        "equipment": {"devices": [{"device": "stage", "identity": "C-887", "serial_number": "7"}]},
        "warnings": budget["warnings"],
    }
    blocks = budget_blocks(uncertainty)
    tables = [b for b in blocks if isinstance(b, Table)]
    assert [t.rows[0][0] for t in tables[:2]] == ["focal_mm", "centroid noise"]
    assert tables[-1].rows[0][:2] == ["stage", "C-887"]
    notes = [b for b in blocks if isinstance(b, Note)]
    assert len(notes) == 1 and "repeatability_urad" in notes[0].text
    # an S-curve section keys its budgets by algorithm; a missing budget is a note, not a crash
    scurve = {"algorithms": {"cog": {"random_x_px": budget}}, "warnings": []}
    assert budget_blocks(scurve, algorithm="cog")[0].rows[0][0] == "random_x_px"
    assert isinstance(budget_blocks(None)[0], Note)
