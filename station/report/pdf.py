"""`write_report_pdf`: a run's report page -> ``report/report.pdf`` through headless Chromium.

The page is printed by Chromium's own print-to-PDF (the DevTools command ``Page.printToPDF``),
so the PDF is what the page's print stylesheet makes of it: A4, `<details>` appendices opened,
boxes that scroll on screen expanded (`PRINT_CSS` is added on top of the page's own print rules),
table rows never split across pages, every font embedded (Chromium embeds subsets). Each page's
footer carries the run id, the page number and the SHA-256 of the run's ``results.json``
(`results_digest`), which ties the paper to the run files.

Chromium is Debian's ``chromium`` + ``chromium-driver``, driven through Selenium, started
offline (no background networking, no component updates, no sync, no QUIC) with a fresh
profile that is removed afterwards. Without it `BrowserMissing` says how to install it.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from html import escape
from pathlib import Path
from typing import Any

from station.errors import BrowserMissing, RunFileError
from station.files import atomic_write_bytes
from station.report.writer import DEFAULT_OUT, HTML_FILE

PDF_FILE = "report.pdf"
INSTALL_HINT = (
    "install Debian's Chromium and its driver (as root): `apt-get install chromium "
    "chromium-driver`, then run the command again"
)
CHROMIUM_ARGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    "--hide-scrollbars",
)
A4_IN = (8.27, 11.69)  # width, height (inches, as printToPDF takes them)
# Added after the page's own styles: the PDF's page box and what must hold whatever the page
# says. The bottom margin holds the two-line footer.
PRINT_CSS = """
@page{size:A4;margin:14mm 13mm 20mm 13mm}
@media print{
*{overflow:visible!important;max-height:none!important}
td,th{overflow-wrap:anywhere;white-space:normal!important}
pre,code{overflow-wrap:anywhere}
pre{white-space:pre-wrap!important}
table{max-width:100%}
img{max-width:100%;box-sizing:border-box}
tr,figure,img{break-inside:avoid}
thead{display:table-header-group}
#signoff{break-inside:avoid}
}
"""
# Opens every <details> (appendices print expanded) and adds PRINT_CSS last in <head>.
_PREPARE_JS = """
document.querySelectorAll('details').forEach(d => { d.open = true; });
const style = document.createElement('style');
style.id = 'station-print';
style.textContent = arguments[0];
document.head.appendChild(style);
return document.querySelectorAll('details').length;
"""


def _executable(*candidates: str) -> str | None:
    for name in candidates:
        found = shutil.which(name)
        if found:
            return found
    return None


def browser_missing() -> str | None:
    """Why headless Chromium cannot be driven here (None when it can)."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "the Python package selenium is not installed (pip install selenium)"
    if _executable("chromium", "chromium-browser") is None:
        return f"Chromium is not installed: {INSTALL_HINT}"
    if _executable("chromedriver") is None:
        return f"chromedriver is not installed: {INSTALL_HINT}"
    return None


@contextmanager
def chromium(width_px: int = 1280, height_px: int = 900) -> Iterator[Any]:
    """A headless Chromium (Selenium `WebDriver`) with a `width_px` x `height_px` viewport.

    Raises `BrowserMissing` when Chromium, its driver or selenium is absent or does not start.
    """
    reason = browser_missing()
    if reason:
        raise BrowserMissing(reason)
    os.environ.setdefault("SE_AVOID_STATS", "true")  # no usage statistics sent by Selenium
    from selenium import webdriver
    from selenium.common.exceptions import WebDriverException
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="station-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = _executable("chromium", "chromium-browser")
    for arg in (*CHROMIUM_ARGS, f"--user-data-dir={profile}"):
        options.add_argument(arg)
    try:
        try:
            driver = webdriver.Chrome(options=options, service=Service(_executable("chromedriver")))
        except WebDriverException as error:
            first = str(error.msg or error).strip().splitlines()[0] if str(error) else ""
            raise BrowserMissing(f"Chromium did not start ({first}); {INSTALL_HINT}") from error
        try:
            set_viewport(driver, width_px, height_px)
            yield driver
        finally:
            driver.quit()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def set_viewport(driver: Any, width_px: int, height_px: int) -> None:
    """Make the page's viewport exactly `width_px` x `height_px` CSS px (window.innerWidth)."""
    metrics = {"width": width_px, "height": height_px, "deviceScaleFactor": 1, "mobile": False}
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", metrics)


@dataclass(frozen=True)
class Footer:
    """What each PDF page's footer says: the run and the digest of its results."""

    run_id: str
    digest_label: str
    digest: str

    def template(self) -> str:
        """The ``footerTemplate`` of printToPDF (Chromium fills pageNumber/totalPages)."""
        line = "display:flex;justify-content:space-between;gap:2em"
        return (
            '<div style="font-family:sans-serif;font-size:7pt;color:#333;width:100%;'
            'margin:0 13mm;">'
            f'<div style="{line}"><span>run {escape(self.run_id)}</span>'
            '<span>page <span class="pageNumber"></span> of <span class="totalPages"></span>'
            "</span></div>"
            f"<div>{escape(self.digest_label)}: {escape(self.digest)}</div></div>"
        )


def results_digest(run_dir: Path | str) -> tuple[str, str]:
    """(label, hex) of what the PDF footer ties the paper to.

    A run: the SHA-256 of its ``results.json``. A parent of sub-runs (a full run): the SHA-256
    of the ``sha256sum`` listing of the sub-runs' ``results.json`` (``cd RUN && sha256sum
    */results.json | sha256sum`` gives the same). A run without results says so.
    """
    root = Path(run_dir)
    own = root / "results.json"
    if own.is_file():
        return "results.json SHA-256", hashlib.sha256(own.read_bytes()).hexdigest()
    subs = sorted(root.glob("*/results.json"), key=lambda p: p.relative_to(root).as_posix())
    if subs:
        listing = "".join(
            f"{hashlib.sha256(p.read_bytes()).hexdigest()}  {p.relative_to(root).as_posix()}\n"
            for p in subs
        )
        label = f"SHA-256 of `sha256sum */results.json` ({len(subs)} sub-runs)"
        return label, hashlib.sha256(listing.encode("utf-8")).hexdigest()
    return "results.json", "none (the run holds no results)"


def run_id(run_dir: Path | str) -> str:
    """The run's id (run.json), or the folder's name for a parent of sub-runs."""
    root = Path(run_dir)
    try:
        header = json.loads((root / "run.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return root.resolve().name
    value = header.get("run_id") if isinstance(header, dict) else None
    return str(value) if value else root.resolve().name


def prepare_print(driver: Any) -> int:
    """Open every `<details>` and add `PRINT_CSS` to the loaded page; returns how many opened."""
    return int(driver.execute_script(_PREPARE_JS, PRINT_CSS))


def print_pdf(driver: Any, html_path: Path, pdf_path: Path, footer: Footer) -> Path:
    """Load `html_path` in `driver` and print it to `pdf_path` (A4, footer on every page)."""
    driver.get(Path(html_path).resolve().as_uri())
    prepare_print(driver)
    printed = driver.execute_cdp_cmd(
        "Page.printToPDF",
        {
            "paperWidth": A4_IN[0],
            "paperHeight": A4_IN[1],
            "preferCSSPageSize": True,
            "printBackground": True,
            "displayHeaderFooter": True,
            "headerTemplate": "<span></span>",
            "footerTemplate": footer.template(),
            "marginTop": 0.55,
            "marginBottom": 0.8,
            "marginLeft": 0.5,
            "marginRight": 0.5,
        },
    )
    pdf_path = Path(pdf_path)
    # atomic, and recorded in the run's checksum index like every file the station writes
    atomic_write_bytes(pdf_path, base64.b64decode(printed["data"]))
    return pdf_path


def report_paths(run_dir: Path | str) -> tuple[Path, Path]:
    """(HTML page, PDF) of `run_dir`'s report folder; `RunFileError` if no page was written."""
    out = Path(run_dir) / DEFAULT_OUT
    html_path = out / HTML_FILE
    if not html_path.is_file():
        raise RunFileError(f"{run_dir} has no report page; run `station report {run_dir}` first")
    return html_path, out / PDF_FILE


def write_report_pdfs(run_dirs: Sequence[Path | str]) -> list[Path]:
    """``RUN/report/report.pdf`` of each run (its HTML report must exist), one browser for all.

    Raises `BrowserMissing` without Chromium (the HTML reports stay as they are).
    """
    pages = [(Path(d), *report_paths(d)) for d in run_dirs]
    written = []
    with chromium() as driver:
        for run_dir, html_path, pdf_path in pages:
            footer = Footer(run_id(run_dir), *results_digest(run_dir))
            written.append(print_pdf(driver, html_path, pdf_path, footer))
    return written


def write_report_pdf(run_dir: Path | str) -> Path:
    """``RUN/report/report.pdf`` from ``RUN/report/index.html`` (see `write_report_pdfs`)."""
    return write_report_pdfs([run_dir])[0]
