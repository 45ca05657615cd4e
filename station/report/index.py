"""`write_index`: one HTML page linking several reports, with each report's verdict.

Sky checks (runs of a procedure that checks a calibration: `calibration_check`, the sky check)
get a table of their own, naming the calibration run each one checked: those passed in and those
found directly in the index's folder. What such a run shows is read by its procedure's own
reader (its results dataclass), handed in by the application with the procedures.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from html import escape
from pathlib import Path

from station.report.html import STYLE, fmt
from station.report.rundata import CheckReader, ReportedProcedure, calibration_checkers
from station.report.writer import DEFAULT_OUT, HTML_FILE, SUMMARY_FILE

SKY_LINES = ("calibrated", "self_calibrated", "classic")


def _summary(html_path: Path) -> dict:
    path = html_path.with_name(SUMMARY_FILE)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def _html_path(item) -> Path:
    html = getattr(item, "html", None)
    path = Path(html if html is not None else item)
    return path / HTML_FILE if path.is_dir() else path


def _header(run_dir: Path) -> dict:
    """The run's run.json ({} when unreadable)."""
    try:
        data = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def _procedure_of(run_dir: Path) -> str | None:
    procedure = _header(run_dir).get("procedure")
    name = procedure.get("name") if isinstance(procedure, dict) else procedure
    return name if isinstance(name, str) else None


def sky_runs(folder: Path | str, checkers: Mapping[str, CheckReader]) -> list[Path]:
    """The run directories directly in `folder` whose procedure checks a calibration (one of
    `checkers`, by name), sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_dir() and _procedure_of(p) in checkers)


def _sky_table(run_dirs: list[Path], index_dir: Path, checkers: Mapping[str, CheckReader]) -> str:
    """The sky checks: link to each report, the calibration run it checked, its verdict."""

    def link(target: Path, text: str) -> str:
        href = Path(os.path.relpath(target.resolve(), index_dir.resolve())).as_posix()
        return f'<a href="{escape(href)}">{escape(text)}</a>'

    body = []
    for run_dir in run_dirs:
        header = _header(run_dir)
        name = str(header.get("run_id") or run_dir.name)
        html_path = run_dir / DEFAULT_OUT / HTML_FILE
        if html_path.is_file():
            cell = link(html_path, name)
        else:
            cell = f"{escape(name)} (no report yet: run <code>station report</code> on it)"
        params = header.get("params") if isinstance(header.get("params"), dict) else {}
        entry = params.get("calibration")
        calibration = str(entry.get("value") if isinstance(entry, dict) else entry or "")
        checked = "—"
        if calibration:
            cal_dir = Path(calibration)
            if not cal_dir.is_absolute():
                cal_dir = run_dir / cal_dir
            # a sub-run of a full run is reported in its parent's report
            pages = [d / DEFAULT_OUT / HTML_FILE for d in (cal_dir, cal_dir.parent)]
            page = next((p for p in pages if p.is_file()), None)
            text = cal_dir.name
            if page is not None and page != pages[0]:
                text = f"{cal_dir.parent.name}/{cal_dir.name}"
            checked = link(page, text) if page is not None else escape(text)
        verdict = str(_summary(html_path).get("verdict", "—"))
        css = verdict if verdict in ("PASS", "FAIL") else "MISSING"
        residuals = _sky_residuals_arcsec(run_dir, checkers)
        figures = "".join(
            f'<td class="num">{escape(fmt(residuals.get(line), 3))}</td>' for line in SKY_LINES
        )
        body.append(
            f"<tr><td>{cell}</td><td>{checked}</td>{figures}"
            f'<td class="v-{css}">{escape(verdict)}</td></tr>'
        )
    columns = ("sky check", "calibration checked")
    columns += tuple(f"residual RMS, {line.replace('_', '-')} [arcsec]" for line in SKY_LINES)
    head = "".join(f"<th>{h}</th>" for h in (*columns, "verdict"))
    return (
        f'<h2 id="sky">Sky checks</h2>\n<table><tr>{head}</tr>\n' + "\n".join(body) + "\n</table>"
    )


def _sky_residuals_arcsec(run_dir: Path, checkers: Mapping[str, CheckReader]) -> Mapping:
    """The pooled per-star residual RMS of each line of a sky run, read by its procedure's
    reader ({} when not analysed, or not readable)."""
    name = _procedure_of(run_dir) or ""
    read = checkers.get(name)
    if read is None:
        return {}
    try:
        results = json.loads((run_dir / "results.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    section = results.get(name) if isinstance(results, dict) else None
    check = read(section) if isinstance(section, dict) else None
    return check.residual_rms_arcsec if check is not None else {}


def write_index(
    paths: list,
    out: Path | str,
    title: str = "Calibration reports",
    procedures: Sequence[ReportedProcedure] = (),
) -> Path:
    """Write an index page at `out` linking each report (`ReportPaths`, its HTML or its folder).

    Links are relative to the index, so the folder can be moved as a whole. Sky checks (runs of
    those `procedures` that declare a `calibration_check`, in `paths` or directly beside the
    index) are listed in a table of their own.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    checkers = calibration_checkers(procedures)
    sky = sky_runs(out.parent, checkers)
    for item in paths:
        html_path = _html_path(item)
        run_dir = html_path.parent.parent
        if _procedure_of(run_dir) in checkers:
            if run_dir.resolve() not in {p.resolve() for p in sky}:
                sky.append(run_dir)
            continue
        summary = _summary(html_path)
        runs = summary.get("runs") if isinstance(summary.get("runs"), list) else []
        runs = [run for run in runs if isinstance(run, dict)]
        href = os.path.relpath(html_path.resolve(), out.parent.resolve())
        verdict = str(summary.get("verdict", "—"))
        # A report of several sub-runs (a full run) is named after its parent folder.
        if len(runs) > 1:
            name = Path(str(summary.get("run_dir") or html_path.parent.parent)).name
        else:
            name = (runs[0].get("run_id") if runs else None) or html_path.parent.parent.name
        procedures = " + ".join(str(run.get("procedure") or "?") for run in runs) or None
        rows.append((href, name, procedures, verdict, len(runs)))
    body = []
    for href, run_id, procedure, verdict, n_runs in rows:
        css = verdict if verdict in ("PASS", "FAIL") else "MISSING"
        link = f'<a href="{escape(Path(href).as_posix())}">{escape(str(run_id))}</a>'
        body.append(
            f"<tr><td>{link}</td><td>{escape(str(procedure or '—'))}</td>"
            f'<td class="v-{css}">{escape(verdict)}</td><td class="num">{n_runs}</td></tr>'
        )
    head = "".join(f"<th>{h}</th>" for h in ("report", "procedure", "verdict", "runs"))
    table = f"<table><tr>{head}</tr>\n" + "\n".join(body) + "\n</table>"
    if sky:
        table += "\n" + _sky_table(sky, out.parent, checkers)
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>"
        f"<h1>{escape(title)}</h1>\n{table}\n</body></html>\n"
    )
    out.write_text(page, encoding="utf-8")
    return out
