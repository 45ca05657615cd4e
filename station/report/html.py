"""Self-contained HTML for a report: markup only, every piece of text escaped here.

The page has no external resources: images are base64 ``data:`` URIs, the style sheet is inline,
the only links are in-page anchors. Callers pass plain text and numbers; nothing they pass is
ever inserted unescaped.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field
from html import escape
from typing import Any

DASH = "—"


def fmt(value: Any, digits: int = 6) -> str:
    """A number with `digits` significant digits, text as is, missing values as a dash."""
    if value is None or value == "":
        return DASH
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}g}" if math.isfinite(value) else DASH
    if isinstance(value, list | tuple):
        return "(" + ", ".join(fmt(v, digits) for v in value) + ")"
    return str(value)


@dataclass
class Table:
    headers: list[str]
    rows: list[list[Any]]
    caption: str = ""


@dataclass
class Image:
    png: bytes
    caption: str
    file_name: str = ""


@dataclass
class Note:
    text: str
    kind: str = "info"  # "info" | "warn" | "error"
    detail: str = ""  # pre-formatted text (a traceback), folded away


@dataclass
class Section:
    title: str
    blocks: list[Table | Image | Note] = field(default_factory=list)
    anchor: str = ""


@dataclass
class Page:
    title: str
    verdict: str
    reasons: list[str]
    status_rows: list[list[Any]]
    checks: Table
    sections: list[Section]
    signoff_rows: list[tuple[str, Any]]
    signoff_verdict: str


STYLE = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:0 auto;max-width:1400px;
padding:0 1.5em 3em;color:#1d232a;background:#fff}
h1{margin:.6em 0 .2em}h2{border-bottom:2px solid #d8dee4;padding-bottom:.2em;margin-top:1.6em}
.banner{font-size:2.6em;font-weight:800;text-align:center;padding:.35em;border-radius:8px;
margin:.5em 0;letter-spacing:.08em;color:#fff}
.PASS{background:#1a7f37}.FAIL{background:#cf222e}.INCOMPLETE{background:#9a6700}
.reasons{margin:.2em 0 1em 1.2em}
table{border-collapse:collapse;margin:.6em 0 1em;font-size:.92em}
th,td{border:1px solid #d0d7de;padding:.25em .6em;text-align:left;vertical-align:top}
th{background:#f6f8fa}td.num{text-align:right;font-variant-numeric:tabular-nums}
caption{caption-side:top;text-align:left;font-weight:600;padding:.2em 0}
.v-PASS{color:#1a7f37;font-weight:700}.v-FAIL{color:#cf222e;font-weight:700}
.v-MISSING,.v-INVALID,.v-UNKNOWN{color:#9a6700;font-weight:700}.v-NA{color:#57606a}
figure{margin:.8em 0}figure img{max-width:100%;border:1px solid #d0d7de}
figcaption{font-size:.9em;color:#57606a}
.note{padding:.5em .8em;border-left:4px solid #0969da;background:#ddf4ff;margin:.6em 0}
.note.warn{border-color:#9a6700;background:#fff8c5}.note.error{border-color:#cf222e;background:#ffebe9}
nav a{margin-right:1em}pre{white-space:pre-wrap;font-size:.85em}
.signoff td{min-width:14em}.sig{margin-top:2.2em;display:flex;gap:3em;flex-wrap:wrap}
.sig div{border-top:1px solid #1d232a;min-width:22em;padding-top:.3em;font-size:.9em}
@media print{nav{display:none}h2{page-break-after:avoid}figure{page-break-inside:avoid}}
"""


def _cell(value: Any) -> str:
    text = fmt(value)
    numeric = isinstance(value, int | float) and not isinstance(value, bool)
    verdict = text if text in ("PASS", "FAIL", "MISSING", "INVALID", "UNKNOWN", "N/A") else ""
    if verdict:
        css = "NA" if verdict == "N/A" else verdict
        return f'<td class="v-{css}">{escape(text)}</td>'
    return f'<td class="num">{escape(text)}</td>' if numeric else f"<td>{escape(text)}</td>"


def table_html(table: Table) -> str:
    parts = ["<table>"]
    if table.caption:
        parts.append(f"<caption>{escape(table.caption)}</caption>")
    parts.append("<tr>" + "".join(f"<th>{escape(str(h))}</th>" for h in table.headers) + "</tr>")
    for row in table.rows:
        parts.append("<tr>" + "".join(_cell(value) for value in row) + "</tr>")
    parts.append("</table>")
    return "\n".join(parts)


def _image_html(image: Image) -> str:
    data = base64.b64encode(image.png).decode("ascii")
    caption = image.caption + (f" (file: {image.file_name})" if image.file_name else "")
    return (
        f'<figure><img alt="{escape(image.caption)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{escape(caption)}</figcaption></figure>"
    )


def _block_html(block: Table | Image | Note) -> str:
    if isinstance(block, Table):
        return table_html(block)
    if isinstance(block, Image):
        return _image_html(block)
    kind = block.kind if block.kind in ("info", "warn", "error") else "info"
    detail = ""
    if block.detail:
        detail = f"<details><summary>details</summary><pre>{escape(block.detail)}</pre></details>"
    return f'<div class="note {kind}">{escape(block.text)}{detail}</div>'


def render_page(page: Page) -> str:
    """The whole report page as one HTML string."""
    verdict = page.verdict if page.verdict in ("PASS", "FAIL", "INCOMPLETE") else "INCOMPLETE"
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{escape(page.title)}</title><style>{STYLE}</style></head><body>",
        f"<h1>{escape(page.title)}</h1>",
        f'<div class="banner {verdict}" id="verdict">{verdict}</div>',
    ]
    if page.reasons:
        out.append('<ul class="reasons">')
        out += [f"<li>{escape(reason)}</li>" for reason in page.reasons]
        out.append("</ul>")
    links = [("status", "Run status"), ("acceptance", "Acceptance")]
    links += [(s.anchor, s.title) for s in page.sections if s.anchor]
    links.append(("signoff", "Sign-off"))
    out.append(
        "<nav>" + "".join(f'<a href="#{escape(a)}">{escape(t)}</a>' for a, t in links) + "</nav>"
    )
    status = Table(
        ["run", "procedure", "status", "modelled lab time", "wall time", "message"],
        page.status_rows,
        "modelled lab time: the plan's duration on the lab bench (moves at the configured "
        "velocities, settling, exposures), the same on a simulated and a real bench",
    )
    out += ['<h2 id="status">Run status</h2>', table_html(status)]
    out += ['<h2 id="acceptance">Acceptance</h2>', table_html(page.checks)]
    for section in page.sections:
        anchor = f' id="{escape(section.anchor)}"' if section.anchor else ""
        out.append(f"<h2{anchor}>{escape(section.title)}</h2>")
        out += [_block_html(block) for block in section.blocks]
    out.append('<h2 id="signoff">Sign-off</h2>')
    rows = [[label, value] for label, value in page.signoff_rows]
    rows.append(["result against the acceptance limits", page.signoff_verdict])
    out.append('<div class="signoff">' + table_html(Table(["item", "value"], rows)))
    out.append(table_html(page.checks) + "</div>")
    out.append(
        '<div class="sig"><div>Operator: name, signature, date</div>'
        "<div>Reviewer: name, signature, date</div></div>"
    )
    out.append("</body></html>")
    return "\n".join(out)


def render_document(title: str, sections: list[Section]) -> str:
    """A plain page of sections (no verdict banner, no sign-off), e.g. a study report."""
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>",
        f"<h1>{escape(title)}</h1>",
    ]
    for section in sections:
        anchor = f' id="{escape(section.anchor)}"' if section.anchor else ""
        out.append(f"<h2{anchor}>{escape(section.title)}</h2>")
        out += [_block_html(block) for block in section.blocks]
    out.append("</body></html>")
    return "\n".join(out)
