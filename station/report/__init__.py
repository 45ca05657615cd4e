"""Calibration reports: a run directory -> HTML page, summary.json, PNG plots, 3-D renders.

`write_report(run_dir, out_dir=None)` writes one report (a parent run's sub-runs all go into
one); `write_index(paths, out)` writes a page linking several reports.
"""

from station.report.index import write_index
from station.report.writer import ReportPaths, write_report

__all__ = ["ReportPaths", "write_index", "write_report"]
