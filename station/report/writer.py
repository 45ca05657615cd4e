"""`write_report`: a run directory -> index.html, summary.json, PNG plots and 3-D renders."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from station.errors import RunFileError
from station.report import render3d
from station.report.html import Image, Note, Page, Section, Table, render_page
from station.report.rundata import ReportedProcedure, RunData, inside, load_runs
from station.report.sections import finite_or_none, key_figures, run_content, safe_stem
from station.report.signoff import acceptance_limits, evaluate, overall_verdict, sign_off
from station.runfile import HEADER_FILE

HTML_FILE = "index.html"
SUMMARY_FILE = "summary.json"
DEFAULT_OUT = "report"


@dataclass(frozen=True)
class ReportPaths:
    """Where a report went. `renders_missing` maps a render name to why it is missing."""

    out_dir: Path
    html: Path
    summary: Path
    verdict: str
    plots: dict[str, Path] = field(default_factory=dict)
    renders: dict[str, Path] = field(default_factory=dict)
    renders_missing: dict[str, str] = field(default_factory=dict)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _refuse_invalid_headers(runs: list[RunData]) -> None:
    """A run whose run.json cannot be read gets no report (a certificate of unknown origin)."""
    for run in runs:
        bad = [p for p in run.problems if p.startswith(f"{HEADER_FILE}:")]
        if bad or ((run.run_dir / HEADER_FILE).exists() and not run.meta):
            reason = bad[0] if bad else f"{HEADER_FILE}: empty"
            raise RunFileError(
                f"{run.run_dir}: {reason}; no report written: run `station verify "
                f"{run.run_dir}` and restore run.json from the run's export or a backup"
            )


def _out_file(out_dir: Path, name: str) -> Path:
    path = out_dir / name
    if not inside(out_dir, path):
        raise RunFileError(f"{name}: report file would land outside {out_dir}; report it as a bug")
    return path


def _do_renders(surfaces: dict, out_dir: Path, enabled: bool) -> dict[str, tuple[Path | None, str]]:
    if not surfaces:
        return {}
    if not enabled:
        reason = "3-D renders were switched off for this report (renders=False)"
        return {name: (None, reason) for name in surfaces}
    works, reason = render3d.probe()
    if not works:
        return {name: (None, reason) for name in surfaces}
    return render3d.render_surfaces(surfaces, out_dir)


def _checks_table(checks) -> Table:
    headers = ["limit", "quantity", "run", "limit value", "measured", "unit", "verdict", "note"]
    rows = [[c.key, c.name, c.run, c.limit, c.value, c.unit, c.verdict, c.note] for c in checks]
    caption = "each limit of [acceptance] in config.toml against the measured value (<= passes)"
    return Table(headers, rows, caption)


def _problems_section(runs: list[RunData]) -> Section | None:
    rows = [[run.title, problem] for run in runs for problem in run.problems]
    if not rows:
        return None
    table = Table(["run", "problem"], rows, "files that could not be read as expected")
    return Section("Run file problems", [table], "problems")


def _software_rows(runs: list[RunData]) -> list[list[Any]]:
    rows = []
    for run in runs:
        software = run.meta.get("software")
        if isinstance(software, dict):
            rows += [[run.title, str(k), v] for k, v in software.items()]
    return rows


def _duration(seconds: float | None) -> str:
    """h:mm:ss, or "—" when the run did not record it."""
    if seconds is None:
        return "—"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}"


def write_report(
    run_dir: Path | str,
    out_dir: Path | str | None = None,
    *,
    procedures: Sequence[ReportedProcedure],
    renders: bool = True,
):
    """Write the report of `run_dir` (a run, or a parent holding sub-runs) into `out_dir`.

    `procedures` are the procedure classes the report knows (the application passes its
    registry, plus an operator's procedure): their sections, arrays and acceptance limits.
    `out_dir` defaults to ``RUN/report``. Returns `ReportPaths`. Raises `RunFileError` when
    `run_dir` holds no run at all; anything less (missing sections, unreadable files, a failing
    3-D renderer) is reported in the page instead.
    """
    root = Path(run_dir)
    runs = load_runs(root, procedures)
    _refuse_invalid_headers(runs)
    out = Path(out_dir) if out_dir is not None else root / DEFAULT_OUT
    out.mkdir(parents=True, exist_ok=True)

    limits = acceptance_limits(runs)
    checks = evaluate(limits, runs, procedures)
    verdict, reasons = overall_verdict(checks, runs)

    sections: list[Section] = []
    figures: dict[str, bytes] = {}
    surfaces: dict = {}
    slots: dict[str, Section] = {}
    used_prefixes: set[str] = set()
    for run in runs:
        prefix = ""
        if len(runs) > 1:
            prefix = safe_stem(run.label if run.label != "." else "main")
            while prefix in used_prefixes:
                prefix += "_"
            used_prefixes.add(prefix)
            prefix += "_"
        content = run_content(run, prefix, procedures)
        sections += content.sections
        figures.update(content.figures)
        surfaces.update(content.surfaces)
        slots.update(content.render_slots)

    plot_paths = {}
    for name, png in figures.items():
        path = _out_file(out, f"{name}.png")
        path.write_bytes(png)
        plot_paths[name] = path

    render_paths: dict[str, Path] = {}
    missing: dict[str, str] = {}
    for name, (path, reason) in _do_renders(surfaces, out, renders).items():
        section = slots[name]
        title = surfaces[name].title
        if path is not None:
            render_paths[name] = path
            section.blocks.append(Image(path.read_bytes(), f"3-D render: {title}", path.name))
        else:
            missing[name] = reason
            section.blocks.append(Note(f"3-D render missing ({title}): {reason}", "warn"))

    problems = _problems_section(runs)
    if problems:
        sections.append(problems)
    software = _software_rows(runs)
    if software:
        table = Table(["run", "package", "version"], software, "software recorded by the run")
        sections.append(Section("Software", [table], "software"))

    signoff = sign_off(runs)
    main = runs[0]
    subject = root.resolve().name if len(runs) > 1 else main.title
    page = Page(
        title=f"Calibration report — {subject}",
        verdict=verdict,
        reasons=reasons,
        status_rows=[
            [
                r.title,
                r.procedure,
                r.status.status,
                _duration(r.status.modelled_s),
                _duration(r.status.wall_elapsed_s),
                r.status.message,
            ]
            for r in runs
        ],
        checks=_checks_table(checks),
        sections=sections,
        signoff_rows=[
            ("operator", signoff.operator),
            ("sensor serial number", signoff.sensor_serial),
            ("run date", signoff.run_date),
            ("config hash", signoff.config_hash),
            ("station software version", signoff.software_version),
            ("report generated", signoff.report_date),
        ],
        signoff_verdict=verdict,
    )
    html_path = _out_file(out, HTML_FILE)
    _write_atomic(html_path, render_page(page))

    summary = {
        "verdict": verdict,
        "reasons": reasons,
        "run_dir": str(root),
        "runs": [
            {
                "label": r.label,
                "run_id": r.meta.get("run_id"),
                "procedure": r.procedure,
                "status": r.status.status,
                "message": r.status.message,
                "problems": r.problems,
                "key_figures": key_figures(r),
            }
            for r in runs
        ],
        "checks": [c.as_dict() for c in checks],
        "signoff": vars(signoff),
        "plots": {name: path.name for name, path in plot_paths.items()},
        "renders": {name: path.name for name, path in render_paths.items()},
        "renders_missing": missing,
        "python": sys.version.split()[0],
    }
    summary_path = _out_file(out, SUMMARY_FILE)
    _write_atomic(summary_path, json.dumps(finite_or_none(summary), indent=2, allow_nan=False))
    return ReportPaths(out, html_path, summary_path, verdict, plot_paths, render_paths, missing)
