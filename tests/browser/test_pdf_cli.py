"""`station report --pdf` and `station demo` with and without Chromium."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from station.app import demo as runner

from .conftest import require_browser, station


def _tiny_run(run_dir: Path) -> Path:
    """A hand-made run that failed before any step (enough for a report page)."""
    run_dir.mkdir(parents=True)
    header = {
        "run_id": run_dir.name,
        "procedure": {"name": "reference-psf", "title": "Reference ePSF"},
        "params": {},
        "operator": "Ada Operator",
        "created_utc": "2026-12-21T12:00:00Z",
    }
    (run_dir / "run.json").write_text(json.dumps(header), encoding="utf-8")
    (run_dir / "config.toml").write_text("", encoding="utf-8")
    events = [{"event": "start"}, {"event": "stop", "status": "failed", "message": "stage: x"}]
    (run_dir / "events.jsonl").write_text("\n".join(json.dumps(e) for e in events) + "\n")
    return run_dir


def _no_browser(monkeypatch, tmp_path: Path) -> None:
    """A PATH on which neither chromium nor chromedriver is found."""
    empty = tmp_path / "empty-path"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))


def test_report_pdf_without_chromium_writes_the_html_and_says_how_to_install(tmp_path, monkeypatch):
    run_dir = _tiny_run(tmp_path / "r")
    _no_browser(monkeypatch, tmp_path)
    result = station("report", run_dir, "--pdf")
    assert result.exit_code == 1
    assert f"report: {run_dir / 'report' / 'index.html'}" in result.output
    assert "apt-get install chromium chromium-driver" in result.stderr
    assert "Traceback" not in result.output + result.stderr
    assert (run_dir / "report" / "index.html").is_file()
    assert not (run_dir / "report" / "report.pdf").exists()


def _fake_demo(monkeypatch) -> None:
    """`station demo` without its runs: two reports written by hand, and an index."""

    def run_demo(out_dir: Path, progress_mode: str = "auto", quick: bool = False) -> Path:
        for name in ("sim-a", "sim-b"):
            (out_dir / name / "report").mkdir(parents=True)
            page = f"<!DOCTYPE html><html><head><title>{name}</title></head><body>{name}</body>"
            (out_dir / name / "report" / "index.html").write_text(page, encoding="utf-8")
        (out_dir / "index.html").write_text("<html></html>", encoding="utf-8")
        return out_dir / "index.html"

    monkeypatch.setattr(runner, "run_demo", run_demo)


def test_demo_says_so_when_it_cannot_write_pdfs(tmp_path, monkeypatch):
    _fake_demo(monkeypatch)
    _no_browser(monkeypatch, tmp_path)
    result = station("demo", "--out", tmp_path / "demo")
    assert result.exit_code == 0, result.output
    assert "no PDFs written: Chromium is not installed" in result.output
    assert "apt-get install chromium chromium-driver" in result.output
    assert not list((tmp_path / "demo").glob("*/report/report.pdf"))


def test_demo_writes_a_pdf_of_every_report(tmp_path, monkeypatch):
    require_browser()
    _fake_demo(monkeypatch)
    result = station("demo", "--out", tmp_path / "demo")
    assert result.exit_code == 0, result.output
    for name in ("sim-a", "sim-b"):
        pdf = tmp_path / "demo" / name / "report" / "report.pdf"
        assert f"pdf: {pdf}" in result.output
        text = subprocess.run(["pdftotext", pdf, "-"], capture_output=True, text=True).stdout
        assert name in text and "run " + name in text and "page 1 of 1" in text
