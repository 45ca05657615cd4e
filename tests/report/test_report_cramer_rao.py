"""The S-curve section's random error / Cramer-Rao bound table (key ``cramer_rao``)."""

from __future__ import annotations

from procedures.scurve.report import cramer_rao_blocks
from procedures.scurve.results import ScurveResults
from station.report.html import Note, Table


def test_ratios_per_algorithm_and_the_bound_in_the_caption():
    raw = {
        "cramer_rao": {"sigma_x_px": 0.00451, "sigma_y_px": 0.00452, "from": "estimated ePSF"},
        "algorithms": {
            "resampling": {"crb_ratio_x": 1.02, "crb_ratio_y": 0.97},
            "cog": {"crb_ratio_x": None, "crb_ratio_y": None},  # noise-free frames
        },
    }
    (table,) = cramer_rao_blocks(ScurveResults.from_json(raw))
    assert isinstance(table, Table)
    assert table.rows == [["resampling", 1.02, 0.97], ["cog", None, None]]
    assert "0.00451 / 0.00452 px" in table.caption and "estimated ePSF" in table.caption


def test_older_runs_and_a_failed_bound():
    assert cramer_rao_blocks(ScurveResults.from_json({"algorithms": {}})) == []
    (note,) = cramer_rao_blocks(
        ScurveResults.from_json({"cramer_rao": {"error": "zero pixel variance"}})
    )
    assert isinstance(note, Note) and note.kind == "warn" and "zero pixel variance" in note.text
