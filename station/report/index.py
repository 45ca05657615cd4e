"""`write_index`: one HTML page linking several reports, with each report's verdict."""

from __future__ import annotations

import json
import os
from html import escape
from pathlib import Path

from station.report.html import STYLE
from station.report.writer import HTML_FILE, SUMMARY_FILE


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


def write_index(paths: list, out: Path | str, title: str = "Calibration reports") -> Path:
    """Write an index page at `out` linking each report (`ReportPaths`, its HTML or its folder).

    Links are relative to the index, so the folder can be moved as a whole.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for item in paths:
        html_path = _html_path(item)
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
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>"
        f"<h1>{escape(title)}</h1>\n{table}\n</body></html>\n"
    )
    out.write_text(page, encoding="utf-8")
    return out
