"""`write_index`: one HTML page linking several reports, with each report's verdict.

Sky checks (runs of the `sky` procedure) get a table of their own, naming the calibration run
each one checked: those passed in and those found directly in the index's folder.
"""

from __future__ import annotations

import json
import os
from html import escape
from pathlib import Path

from station.report.html import STYLE, fmt
from station.report.writer import DEFAULT_OUT, HTML_FILE, SUMMARY_FILE

SKY_PROCEDURE = "sky"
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


def _is_sky(run_dir: Path) -> bool:
    procedure = _header(run_dir).get("procedure")
    name = procedure.get("name") if isinstance(procedure, dict) else procedure
    return name == SKY_PROCEDURE


def sky_runs(folder: Path | str) -> list[Path]:
    """The run directories directly in `folder` whose procedure is `sky`, by name."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_dir() and _is_sky(p))


def _sky_table(run_dirs: list[Path], index_dir: Path) -> str:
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
        residuals = _sky_residuals_arcsec(run_dir)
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


def _sky_residuals_arcsec(run_dir: Path) -> dict:
    """The pooled per-star residual RMS of each line of a sky run ({} when not analysed)."""
    try:
        results = json.loads((run_dir / "results.json").read_text(encoding="utf-8"))
        pooled = results["sky"]["residual_rms_arcsec"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        return {}
    return pooled if isinstance(pooled, dict) else {}


def write_index(paths: list, out: Path | str, title: str = "Calibration reports") -> Path:
    """Write an index page at `out` linking each report (`ReportPaths`, its HTML or its folder).

    Links are relative to the index, so the folder can be moved as a whole. Sky checks (in
    `paths` or run directories directly beside the index) are listed in a table of their own.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    sky = sky_runs(out.parent)
    for item in paths:
        html_path = _html_path(item)
        run_dir = html_path.parent.parent
        if _is_sky(run_dir):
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
        table += "\n" + _sky_table(sky, out.parent)
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>"
        f"<h1>{escape(title)}</h1>\n{table}\n</body></html>\n"
    )
    out.write_text(page, encoding="utf-8")
    return out
