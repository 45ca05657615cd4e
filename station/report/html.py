"""Self-contained HTML for a report: markup only, every piece of text escaped here.

The page has no external resources: images are base64 ``data:`` URIs, the style sheet is inline,
the only links are in-page anchors. Callers pass plain text and numbers; nothing they pass is
ever inserted unescaped.
"""

from __future__ import annotations

import base64
import math
import re
from dataclasses import dataclass, field
from html import escape
from typing import Any

import numpy as np

DASH = "—"
MAX_INLINE_ITEMS = 8  # longer lists and mappings are summarised, not printed


def fmt(value: Any, digits: int = 6) -> str:
    """A number with `digits` significant digits, text as is, missing values as a dash; never a
    Python repr: a short list prints as ``(a, b)``, a long one as ``n values``, a mapping as
    ``key: value; ...``, a bool as yes/no, numpy scalars as their number."""
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or value == "":
        return DASH
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}g}" if math.isfinite(value) else DASH
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, list | tuple):
        if len(value) > MAX_INLINE_ITEMS or any(isinstance(v, list | tuple | dict) for v in value):
            return f"{len(value)} values"
        return "(" + ", ".join(fmt(v, digits) for v in value) + ")"
    if isinstance(value, dict):
        if len(value) > MAX_INLINE_ITEMS:
            return f"{len(value)} entries"
        return "; ".join(f"{k}: {fmt(v, digits)}" for k, v in value.items()) or DASH
    return str(value)


class Unbroken(str):
    """Cell text that a narrow column breaks only between figures (at ``; `` and `` = ``),
    never inside one (``0.0104 ± 0.0015 px``): each figure is a no-wrap span."""

    SEPARATORS = re.compile(r"(;\s+| = )")

    def html(self) -> str:
        pieces = self.SEPARATORS.split(self)
        return "".join(
            escape(p) if i % 2 else f'<span class="nb">{escape(p)}</span>'
            for i, p in enumerate(pieces)
            if p
        )


@dataclass
class Table:
    """`headers` empty: no header row; `css`: the table's class (``figures``, ``identity``)."""

    headers: list[str]
    rows: list[list[Any]]
    caption: str = ""
    css: str = ""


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
    """A certificate: the summary first (`summary` blocks under the verdict), one section per
    procedure, the diagnostic `appendices` (collapsed ``<details class="appendix">``; expanded
    in print where the browser supports ``::details-content``, else the PDF writer sets their
    ``open`` attribute), then the sign-off."""

    title: str
    verdict: str
    reasons: list[str]
    headline: str
    summary: list[Table | Image | Note]
    sections: list[Section]
    appendices: list[Section]
    signoff_rows: list[tuple[str, Any]]
    signoff_verdict: str


STYLE = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:0 auto;max-width:1200px;
padding:0 1.5em 3em;color:#1d232a;background:#fff;line-height:1.35}
h1{margin:.5em 0 .1em;font-size:1.7em}h2{border-bottom:2px solid #d8dee4;padding-bottom:.2em;
margin-top:1.6em}h3{margin:1em 0 .3em;font-size:1.05em}
.subtitle{color:#57606a;margin:0 0 .6em}
.banner{font-size:1.6em;font-weight:800;text-align:center;padding:.2em .6em;border-radius:6px;
letter-spacing:.08em;color:#fff;display:inline-block;min-width:8em}
.PASS{background:#1a7f37}.FAIL{background:#cf222e}.INCOMPLETE{background:#9a6700}
.verdict-row{display:flex;gap:1.2em;align-items:center;flex-wrap:wrap;margin:.4em 0 .6em}
.reasons{margin:0;padding-left:1.2em;font-size:.92em}
.summary{border:2px solid #d0d7de;border-radius:8px;padding:.2em 1em .6em;margin:.6em 0 1.2em}
.table-scroll{overflow-x:auto;max-width:100%;margin:.5em 0 .9em}
table{border-collapse:collapse;font-size:.92em}
th,td{border:1px solid #d0d7de;padding:.22em .55em;text-align:left;vertical-align:top;
overflow-wrap:break-word}
th{background:#f6f8fa}td.num{text-align:right;font-variant-numeric:tabular-nums;
white-space:nowrap}
table.figures td:nth-child(2){font-variant-numeric:tabular-nums;font-weight:600;
text-align:left;white-space:normal;min-width:16em}table.figures td:first-child{min-width:12em}
table.figures,table.wide{width:100%}.summary h2{margin:.2em 0 .3em;font-size:1.25em;border:none}
table.identity td:nth-child(odd){font-weight:600;background:#f6f8fa;white-space:nowrap}
table.identity{width:100%}.headline{font-size:1.05em}.nb{white-space:nowrap}
caption{caption-side:top;text-align:left;font-weight:600;padding:.2em 0}
.v-PASS{color:#1a7f37;font-weight:700}.v-FAIL{color:#cf222e;font-weight:700}
.v-MISSING,.v-INVALID,.v-UNKNOWN{color:#9a6700;font-weight:700}.v-NA{color:#57606a}
figure{margin:.8em 0}figure img{max-width:100%;max-height:640px;width:auto;height:auto;
border:1px solid #d0d7de}
figcaption{font-size:.9em;color:#57606a}
.note{padding:.4em .8em;border-left:4px solid #0969da;background:#ddf4ff;margin:.5em 0}
.note.warn{border-color:#9a6700;background:#fff8c5}.note.error{border-color:#cf222e;background:#ffebe9}
nav{font-size:.9em;margin:.4em 0}nav a{margin-right:1em}pre{white-space:pre-wrap;font-size:.85em}
details.appendix{border:1px solid #d0d7de;border-radius:6px;padding:.3em .8em;margin:.5em 0}
details.appendix>summary{font-weight:600;cursor:pointer}
.signoff td{min-width:14em}table.sig{width:100%;margin-top:1em}
table.sig td{height:2.6em;vertical-align:bottom}table.sig td:first-child{width:8em;font-weight:600}
@media print{
nav{display:none}h2,h3{break-after:avoid;page-break-after:avoid}
figure,tr,.sig,.signoff{break-inside:avoid;page-break-inside:avoid}
details::details-content{content-visibility:visible;display:block}
details>summary{list-style:none}
.table-scroll{overflow:visible}table{font-size:.8em}td,th{white-space:normal;overflow-wrap:anywhere}
body{max-width:none;padding:0}}
"""


def _cell(value: Any) -> str:
    if isinstance(value, Unbroken):
        return f"<td>{value.html()}</td>"
    text = fmt(value)
    number = isinstance(value, int | float) and not isinstance(value, bool)
    numeric = number or (" ± " in text and text[:1] in "0123456789+-−.")  # not a sentence
    verdict = text if text in ("PASS", "FAIL", "MISSING", "INVALID", "UNKNOWN", "N/A") else ""
    if verdict:
        css = "NA" if verdict == "N/A" else verdict
        return f'<td class="v-{css}">{escape(text)}</td>'
    return f'<td class="num">{escape(text)}</td>' if numeric else f"<td>{escape(text)}</td>"


def table_html(table: Table) -> str:
    """A table in its own horizontal scroll box: a wide table scrolls there, nothing is cut."""
    klass = f' class="{escape(table.css)}"' if table.css else ""
    parts = [f'<div class="table-scroll"><table{klass}>']
    if table.caption:
        parts.append(f"<caption>{escape(table.caption)}</caption>")
    if table.headers:
        headers = "".join(f"<th>{escape(str(h))}</th>" for h in table.headers)
        parts.append(f"<tr>{headers}</tr>")
    for row in table.rows:
        parts.append("<tr>" + "".join(_cell(value) for value in row) + "</tr>")
    parts.append("</table></div>")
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


def _section_html(section: Section, level: int = 2) -> list[str]:
    anchor = f' id="{escape(section.anchor)}"' if section.anchor else ""
    out = [f"<h{level}{anchor}>{escape(section.title)}</h{level}>"]
    return out + [_block_html(block) for block in section.blocks]


def render_page(page: Page) -> str:
    """The whole certificate as one HTML string (no script, no external resource)."""
    verdict = page.verdict if page.verdict in ("PASS", "FAIL", "INCOMPLETE") else "INCOMPLETE"
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{escape(page.title)}</title><style>{STYLE}</style></head><body>",
        f"<h1>{escape(page.title)}</h1>",
        '<section class="summary" id="summary"><h2>Summary</h2>',
        f'<div class="verdict-row"><div class="banner {verdict}" id="verdict">{verdict}</div>',
    ]
    out.append(f'<div class="headline">{escape(page.headline)}')
    if page.reasons:
        out.append('<ul class="reasons">')
        out += [f"<li>{escape(reason)}</li>" for reason in page.reasons]
        out.append("</ul>")
    out.append("</div></div>")
    out += [_block_html(block) for block in page.summary]
    out.append("</section>")
    links = [(s.anchor, s.title) for s in page.sections if s.anchor]
    if page.appendices:
        links.append(("appendices", "Appendices"))
    links.append(("signoff", "Sign-off"))
    out.append(
        "<nav>" + "".join(f'<a href="#{escape(a)}">{escape(t)}</a>' for a, t in links) + "</nav>"
    )
    for section in page.sections:
        out += _section_html(section)
    if page.appendices:
        out.append('<h2 id="appendices">Appendices (diagnostics)</h2>')
        for section in page.appendices:
            anchor = f' id="{escape(section.anchor)}"' if section.anchor else ""
            out.append(
                f'<details class="appendix"{anchor}><summary>{escape(section.title)}</summary>'
            )
            out += [_block_html(block) for block in section.blocks]
            out.append("</details>")
    out.append('<section class="signoff" id="signoff"><h2>Sign-off</h2>')
    rows = [[label, value] for label, value in page.signoff_rows]
    rows.append(["result against the acceptance limits", page.signoff_verdict])
    out.append(table_html(Table(["item", "value"], rows)))
    sign = Table(
        ["", "operator", "reviewer"],
        [[item, "", ""] for item in ("name", "role", "date", "signature")],
        "signatures: by signing, the operator and the reviewer confirm this certificate",
        "sig",
    )
    out.append(table_html(sign) + "</section>")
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
        out += _section_html(section)
    out.append("</body></html>")
    return "\n".join(out)
