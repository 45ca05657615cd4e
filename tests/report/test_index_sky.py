"""The demo's index page links the sky check when one was run, with the calibration it checked."""

from __future__ import annotations

import json
import re
from pathlib import Path

from procedures.registry import BUILT_IN
from station.report import write_index
from station.report import write_report as _write_report
from station.report.index import sky_runs
from station.report.rundata import calibration_checkers
from tests.report.conftest import sky_section


def write_report(run_dir: Path):
    return _write_report(run_dir, procedures=BUILT_IN, renders=False)


def _sky_run(run_dir: Path, calibration: str, verdict: str | None) -> Path:
    """A hand-made run directory of the `sky` procedure (its report page if `verdict`)."""
    run_dir.mkdir(parents=True)
    header = {
        "run_id": run_dir.name,
        "procedure": {"name": "sky", "title": "Sky check", "class": "procedures.sky.Sky"},
        "params": {"calibration": {"value": calibration, "unit": ""}},
    }
    (run_dir / "run.json").write_text(json.dumps(header), encoding="utf-8")
    if verdict is not None:
        (run_dir / "report").mkdir()
        (run_dir / "report" / "index.html").write_text("<html></html>", encoding="utf-8")
        summary = {"verdict": verdict, "runs": [{"run_id": run_dir.name, "procedure": "sky"}]}
        (run_dir / "report" / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    return run_dir


def test_index_links_the_sky_check_and_the_calibration_it_checked(tmp_path, run_factory):
    out = tmp_path / "demo"
    full = write_report(run_factory(out / "sim-he2011", arrays=False))
    calibration = out / "sim-he2011" / "03-distortion"
    calibration.mkdir()  # a sub-run: reported in its parent's report
    sky = _sky_run(out / "sky-he", str(calibration), "PASS")
    rms = {"calibrated": 0.625, "classic": 27.1, "self_calibrated": 0.673}
    results = {"sky": sky_section(rms, str(calibration))}
    (sky / "results.json").write_text(json.dumps(results), encoding="utf-8")
    unreported = _sky_run(out / "sky-late", str(out / "elsewhere"), None)
    assert sky_runs(out, calibration_checkers(BUILT_IN)) == [sky, unreported]
    assert sky_runs(out, {}) == []  # no procedure handed in that checks a calibration

    # the sky runs are found beside it
    index = write_index([full], out / "index.html", procedures=BUILT_IN)
    html = index.read_text(encoding="utf-8")
    hrefs = re.findall(r'href="([^"]+)"', html)
    # the calibration's report (report table); the sky check and the calibration it checked
    assert hrefs == [
        "sim-he2011/report/index.html",
        "sky-he/report/index.html",
        "sim-he2011/report/index.html",
    ]
    sky_part = html.split('<h2 id="sky">Sky checks</h2>')[1]
    rows = re.findall(r"<tr>(.*?)</tr>", sky_part)
    assert len(rows) == 3  # heading + two sky checks, by name
    assert '<a href="sky-he/report/index.html">sky-he</a>' in rows[1]
    assert '<a href="sim-he2011/report/index.html">sim-he2011/03-distortion</a>' in rows[1]
    assert ">PASS<" in rows[1]
    # the pooled residuals, read through the sky results' dataclass: calibrated, self, classic
    assert re.findall(r'<td class="num">([^<]*)</td>', rows[1]) == ["0.625", "0.673", "27.1"]
    assert "sky-late" in rows[2] and "no report yet" in rows[2] and "elsewhere" in rows[2]
    # a sky run passed in is listed once, in the sky table only
    again = write_index([full, sky / "report" / "index.html"], out / "index.html", procedures=())
    assert 'id="sky"' not in again.read_text(encoding="utf-8")  # without the sky procedure
    again = write_index(
        [full, sky / "report" / "index.html"], out / "index.html", procedures=BUILT_IN
    )
    assert again.read_text(encoding="utf-8").count('href="sky-he/report/index.html"') == 1


def test_index_without_a_sky_check_has_no_sky_table(tmp_path, run_factory):
    report = write_report(run_factory(tmp_path / "cao", arrays=False))
    html = write_index([report], tmp_path / "index.html").read_text(encoding="utf-8")
    assert "Sky checks" not in html
