"""Each report of a reduced run, in headless Chromium and as its PDF (issue 22, part C).

The page fits 1280 and 800 px, opens on its summary (`section#summary`), loads every image,
resolves every link without leaving the folder, shows no Python/numpy repr; the PDF is A4
with its fonts embedded, a footer (run id, page, SHA-256 of the results) on every page, the
summary's figures in its text and the sign-off block on its last page.
"""

from __future__ import annotations

import hashlib
import re
import subprocess
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

from station.report.pdf import prepare_print, set_viewport

from .conftest import REPORT_NAMES, Report

SUMMARY = "section#summary"
SIGNOFF = "#signoff"
FIRST_SCREEN_PX = 900
A4_CONTENT_PX = 695  # 210 mm - 2 x 13 mm of margin, at 96 CSS px per inch
REPR_PATTERNS = ("{'", "[[", "np.float64(", "array(")
REPR_CELLS = ("None", "True", "False", "nan")
NUMBER = re.compile(r"\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _open(driver, report: Report, width_px: int, height_px: int = FIRST_SCREEN_PX):
    driver.execute_cdp_cmd("Emulation.setEmulatedMedia", {"media": "screen"})
    set_viewport(driver, width_px, height_px)
    driver.get(report.html.resolve().as_uri())
    return driver


def _pdf_text(pdf: Path, page: int | None = None) -> str:
    pages = ["-f", str(page), "-l", str(page)] if page else []
    return subprocess.run(
        ["pdftotext", *pages, str(pdf), "-"], capture_output=True, text=True, check=True
    ).stdout


def _pdf_pages(pdf: Path) -> int:
    info = subprocess.run(["pdfinfo", str(pdf)], capture_output=True, text=True, check=True)
    return int(re.search(r"^Pages:\s+(\d+)", info.stdout, re.M).group(1))


def _results_digest(run_dir: Path) -> str:
    """Independently of the PDF writer: sha256 of results.json, or of `sha256sum
    */results.json` for a full run; the footer's "results.json: none" without results."""
    own = run_dir / "results.json"
    if own.is_file():
        return hashlib.sha256(own.read_bytes()).hexdigest()
    subs = sorted(p.relative_to(run_dir).as_posix() for p in run_dir.glob("*/results.json"))
    if not subs:
        return "results.json: none"
    listing = subprocess.run(
        ["sha256sum", *subs], cwd=run_dir, capture_output=True, check=True
    ).stdout
    return hashlib.sha256(listing).hexdigest()


@pytest.fixture(params=REPORT_NAMES)
def report(request, reports) -> Report:
    return reports[request.param]


@pytest.mark.parametrize("width_px", [1280, 800])
def test_page_fits_the_window(browser, report, width_px):
    _open(browser, report, width_px)
    scroll, inner = browser.execute_script(
        "return [document.documentElement.scrollWidth, window.innerWidth]"
    )
    assert inner == width_px
    assert scroll <= inner, f"{report.name}: the page is {scroll} px wide at {inner} px"


def test_summary_is_the_first_section_on_the_first_screen(browser, report):
    _open(browser, report, 1280)
    browser.save_screenshot(str(report.run_dir / "report" / "screenshot-first-screen-1280.png"))
    found = browser.execute_script(
        """
        const summary = document.querySelector(arguments[0]);
        const first = document.querySelector('section');
        if (!summary) return null;
        return {first: first === summary,
                top: summary.getBoundingClientRect().top + window.scrollY};
        """,
        SUMMARY,
    )
    assert found is not None, f"{report.name}: no {SUMMARY} in the page"
    element = browser.find_element("css selector", SUMMARY)
    element.screenshot(str(report.run_dir / "report" / "screenshot-summary-1280.png"))
    assert found["first"], f"{report.name}: {SUMMARY} is not the page's first section"
    assert found["top"] < FIRST_SCREEN_PX, f"{report.name}: summary starts at {found['top']} px"


def test_every_image_loads(browser, report):
    _open(browser, report, 1280)
    images = browser.execute_script(
        "return [...document.images].map(i => [i.alt, i.complete && i.naturalWidth])"
    )
    broken = [alt for alt, width in images if not width]
    assert not broken, f"{report.name}: images that did not load: {broken}"
    if report.name in ("scurve", "distortion"):
        assert len(images) >= 2  # the plots of its procedures


def test_every_link_resolves_inside_the_folder(browser, report):
    _open(browser, report, 1280)
    links = browser.execute_script(
        """
        const refs = [...document.querySelectorAll('a[href]')]
            .map(a => ['a', a.getAttribute('href')]);
        for (const el of document.querySelectorAll('[src]'))
            refs.push([el.tagName.toLowerCase(), el.getAttribute('src')]);
        for (const el of document.querySelectorAll('link[href]'))
            refs.push(['link', el.getAttribute('href')]);
        return refs;
        """
    )
    problems = []
    for tag, ref in links:
        parts = urlsplit(ref)
        if tag != "a" and parts.scheme == "data":
            continue  # an embedded image
        if parts.scheme or parts.netloc:
            problems.append(f"{tag} {ref!r}: leaves the report (external or absolute URL)")
        elif ref.startswith("#"):
            target = unquote(ref[1:])
            script = "return !!document.getElementById(arguments[0])"
            if not browser.execute_script(script, target):
                problems.append(f"{tag} {ref!r}: no element with that id")
        elif not (report.html.parent / unquote(parts.path)).exists():
            problems.append(f"{tag} {ref!r}: no such file beside the report")
    assert not problems, f"{report.name}: " + "; ".join(problems)
    scripts = browser.execute_script("return document.scripts.length")
    assert scripts == 0, f"{report.name}: the report carries {scripts} script(s)"
    source = report.html.read_text(encoding="utf-8")
    urls = re.findall(r"(?:https?|ftp)://[^\s\"'<>)]+", source)
    urls = [u for u in urls if not u.startswith("http://www.w3.org/")]  # XML namespaces
    assert not urls, f"{report.name}: external URLs in the HTML: {urls[:5]}"


def test_no_python_or_numpy_repr_in_the_page(browser, report):
    _open(browser, report, 1280)
    text, cells = browser.execute_script(
        """return [document.body.textContent,
                   [...document.querySelectorAll('td,th')].map(c => c.textContent.trim())]"""
    )
    found = [p for p in REPR_PATTERNS if p in text]
    for pattern in found:
        at = text.index(pattern)
        found[found.index(pattern)] = f"{pattern!r} in ...{text[max(0, at - 60) : at + 60]!r}"
    bad_cells = sorted({c for c in cells if c in REPR_CELLS})
    assert not found and not bad_cells, f"{report.name}: reprs {found}, table cells {bad_cells}"


def test_print_opens_the_appendices_and_clips_nothing(browser, report):
    _open(browser, report, A4_CONTENT_PX)
    browser.execute_cdp_cmd("Emulation.setEmulatedMedia", {"media": "print"})
    prepare_print(browser)  # what the PDF writer does before printing
    state = browser.execute_script(
        """
        const closed = [...document.querySelectorAll('details')].filter(d => !d.open).length;
        const clipped = [];
        for (const el of document.querySelectorAll('body *')) {
            const s = getComputedStyle(el);
            const boxes = ['auto', 'scroll', 'hidden', 'clip'];
            const x = boxes.includes(s.overflowX) && el.scrollWidth > el.clientWidth + 1;
            const y = boxes.includes(s.overflowY) && el.scrollHeight > el.clientHeight + 1;
            if (x || y) clipped.push(el.tagName + '.' + el.className);
        }
        const split = [...document.querySelectorAll('tr')]
            .filter(r => getComputedStyle(r).breakInside !== 'avoid').length;
        const wide = [...document.querySelectorAll('body *')]
            .filter(e => e.getBoundingClientRect().right > window.innerWidth + 1)
            .slice(0, 3).map(e => e.tagName + ' ' + e.textContent.trim().slice(0, 60));
        return {closed, clipped, split, wide, scroll: document.documentElement.scrollWidth,
                inner: window.innerWidth};
        """
    )
    assert state["closed"] == 0
    assert not state["clipped"], f"{report.name}: boxes clipped in print: {state['clipped'][:5]}"
    assert state["split"] == 0, f"{report.name}: {state['split']} table rows may split"
    # wider, Chromium shrinks every page of the PDF to fit (and cuts beyond 1/1.33)
    assert state["scroll"] <= state["inner"], (
        f"{report.name}: in print the page is {state['scroll']} px wide on a "
        f"{state['inner']} px A4 line: the PDF is shrunk to fit or cut; widest: {state['wide']}"
    )


def test_pdf_is_a4_with_embedded_fonts_and_a_footer_on_every_page(reports, report):
    info = subprocess.run(["pdfinfo", str(report.pdf)], capture_output=True, text=True)
    assert info.returncode == 0, info.stderr
    assert re.search(r"^Page size:.*\(A4\)", info.stdout, re.M), info.stdout
    fonts = subprocess.run(
        ["pdffonts", str(report.pdf)], capture_output=True, text=True, check=True
    ).stdout.splitlines()[2:]
    assert fonts, "the PDF has no fonts"
    # columns: name type encoding emb sub uni object ID; "emb" is the 4th from the right
    not_embedded = [line for line in fonts if line.split()[-5] != "yes"]
    assert not not_embedded, not_embedded
    n_pages = _pdf_pages(report.pdf)
    digest = _results_digest(report.run_dir)
    run_id = report.run_dir.name  # a run's id is its folder's name; a full run's, the parent's
    for page in range(1, n_pages + 1):
        text = " ".join(_pdf_text(report.pdf, page).split())
        assert f"run {run_id}" in text, f"page {page}: no run id"
        assert f"page {page} of {n_pages}" in text, f"page {page}: no page number"
        assert digest in text, f"page {page}: no results digest {digest}"


def test_pdf_holds_the_summary_figures_and_ends_with_the_sign_off(browser, report):
    _open(browser, report, 1280)
    summary = browser.execute_script(
        "const s = document.querySelector(arguments[0]); return s ? s.innerText : null", SUMMARY
    )
    assert summary is not None, f"{report.name}: no {SUMMARY} in the page"
    pdf_text = _pdf_text(report.pdf)
    figures = NUMBER.findall(summary)
    if report.name in ("scurve", "distortion"):
        assert len(figures) >= 3, f"{report.name}: the summary states no figures: {summary!r}"
    pdf_figures = set(NUMBER.findall(pdf_text))
    missing = [figure for figure in figures if figure not in pdf_figures]
    assert not missing, f"{report.name}: summary figures not in the PDF's text: {missing}"
    first_line = summary.strip().splitlines()[0].strip()
    assert " ".join(first_line.split()) in " ".join(pdf_text.split())

    signoff = browser.execute_script(
        """
        const s = document.querySelector(arguments[0]);
        if (!s) return null;
        const after = e => s.compareDocumentPosition(e) & Node.DOCUMENT_POSITION_FOLLOWING;
        const later = [...document.querySelectorAll('section, h2')].filter(
            e => !s.contains(e) && after(e));
        return {heading: s.innerText.trim().split('\\n')[0], later: later.length};
        """,
        SIGNOFF,
    )
    assert signoff is not None, f"{report.name}: no {SIGNOFF} in the page"
    assert signoff["later"] == 0, f"{report.name}: sections follow the sign-off block"
    last = " ".join(_pdf_text(report.pdf, _pdf_pages(report.pdf)).split())
    assert signoff["heading"] in last, f"{report.name}: sign-off heading not on the last page"
    assert "signature" in last.lower(), f"{report.name}: no signature line on the last page"
