"""Reports from synthetic run directories: files, verdicts, escaping, missing parts, safety."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from procedures.registry import BUILT_IN
from station.errors import RunFileError
from station.report import write_index
from station.report import write_report as _write_report
from station.report.html import fmt
from station.report.sections import safe_stem


def write_report(run_dir, out_dir=None, **options):
    """The report with the built-in procedures handed in (as `station report` does)."""
    return _write_report(run_dir, out_dir, procedures=BUILT_IN, **options)


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _strict_json(path: Path):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=refuse)


VOID_TAGS = {"meta", "img", "br", "hr", "link", "input"}


class _RefCollector(HTMLParser):
    """Collects src/href attributes and tag names, and checks that tags nest properly."""

    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []
        self.tags: set[str] = set()
        self.open: list[str] = []
        self.misnested: list[str] = []

    def handle_starttag(self, tag, attrs) -> None:
        self.tags.add(tag)
        self.refs += [value or "" for name, value in attrs if name in ("src", "href")]
        if tag not in VOID_TAGS:
            self.open.append(tag)

    def handle_endtag(self, tag) -> None:
        if self.open and self.open[-1] == tag:
            self.open.pop()
        else:
            self.misnested.append(tag)


def _parse(html: str) -> _RefCollector:
    collector = _RefCollector()
    collector.feed(html)
    return collector


def _external_refs(html: str) -> list[str]:
    refs = _parse(html).refs
    return [r for r in refs if not (r.startswith("data:image/png;base64,") or r.startswith("#"))]


def _banner(html: str) -> str:
    match = re.search(r'<div class="banner (\w+)" id="verdict">(\w+)</div>', html)
    assert match, "no verdict banner"
    assert match.group(1) == match.group(2)
    return match.group(1)


def _changed(data: dict, **changes) -> dict:
    """`data` with ``section__key__key=value`` changes applied (in place, returned)."""
    for dotted, value in changes.items():
        section, *keys = dotted.split("__")
        target = data[section]
        for key in keys[:-1]:
            target = target[key]
        target[keys[-1]] = value
    return data


def test_complete_run_passes_and_writes_all_files(good_run: Path) -> None:
    paths = write_report(good_run, renders=False)
    assert paths.out_dir == good_run / "report"
    assert paths.verdict == "PASS"
    for name in ("epsf", "scurve", "distortion", "residuals"):
        assert paths.plots[name].read_bytes().startswith(PNG_MAGIC)
    html = paths.html.read_text(encoding="utf-8")
    assert _banner(html) == "PASS"
    assert _external_refs(html) == []
    assert html.count("data:image/png;base64,") == 4
    parsed = _parse(html)
    assert parsed.open == [] and parsed.misnested == []  # well-formed page
    summary = _strict_json(paths.summary)
    assert summary["verdict"] == "PASS"
    assert {c["verdict"] for c in summary["checks"]} == {"PASS"}
    assert len(summary["checks"]) == 5  # scurve x and y, focal, hold-out, angular distance
    figures = summary["runs"][0]["key_figures"]
    assert figures["distortion"]["focal_mm"] == pytest.approx(51.5031)
    assert figures["distortion"]["angular_distance_calibrated_arcsec"] == pytest.approx(
        1.13445, rel=1e-4
    )
    # papers' figures are printed beside the station's
    for number in ("0.148", "0.024", "0.008", "0.006", "51.582"):
        assert number in html


@pytest.mark.parametrize(
    ("change", "failing_key"),
    [
        ({"scurve__algorithms__resampling__rms_x_px": 0.0101}, "scurve_rms_max_px"),
        ({"distortion__focal_mm": 51.5051}, "focal_error_max_um"),  # 5.1 um off the truth
        ({"distortion__holdout_rms_px": 0.06}, "holdout_rms_max_px"),
        ({"distortion__angular_distance_calibrated_rad": 1.0e-5}, "angular_distance_max_arcsec"),
    ],
)
def test_each_limit_can_fail_the_report(
    base_results, tmp_path, run_factory, change, failing_key
) -> None:
    run = run_factory(
        tmp_path / "run", result_sections=_changed(base_results, **change), arrays=False
    )
    paths = write_report(run, renders=False)
    assert paths.verdict == "FAIL"
    assert _banner(paths.html.read_text(encoding="utf-8")) == "FAIL"
    summary = _strict_json(paths.summary)
    failed = {c["key"] for c in summary["checks"] if c["verdict"] == "FAIL"}
    assert failed == {failing_key}


def test_value_at_the_limit_passes(base_results, tmp_path, run_factory) -> None:
    sections = _changed(base_results, distortion__holdout_rms_px=0.05)
    run = run_factory(tmp_path / "r", result_sections=sections, arrays=False)
    paths = write_report(run, renders=False)
    assert paths.verdict == "PASS"


def test_hostile_text_is_escaped_and_names_cannot_make_paths(
    base_results, tmp_path, run_factory
) -> None:
    hostile = "<script>alert(1)</script>"
    sections = base_results
    sections["scurve"]["algorithms"][hostile] = {"rms_x_px": 0.1, "rms_y_px": 0.1}
    run = run_factory(
        tmp_path / "run",
        operator=hostile,
        status="aborted",
        message='<img src=x onerror="alert(2)">',
        result_sections=sections,
    )
    arrays = dict(np.load(run / "results/distortion.npz"))
    arrays["residual_../../../evil"] = arrays["residual_brown"]
    np.savez(run / "results/distortion.npz", **arrays)
    config = (run / "config.toml").read_text() + f'\n[sensor]\nserial_number = "{hostile}"\n'
    (run / "config.toml").write_text(config)

    paths = write_report(run, renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert "<script" not in html.lower()
    assert "<img src=x" not in html
    assert "script" not in _parse(html).tags
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "&lt;img src=x onerror=&quot;alert(2)&quot;&gt;" in html
    assert _external_refs(html) == []
    assert _banner(html) == "INCOMPLETE"  # aborted run
    assert not list(tmp_path.glob("**/evil*"))
    written = {p.resolve() for p in tmp_path.rglob("*.png")}
    assert all(p.is_relative_to(paths.out_dir.resolve()) for p in written)


def test_missing_sections_and_files_give_incomplete(tmp_path: Path) -> None:
    run = tmp_path / "bare"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"run_id": "bare-1"}))
    paths = write_report(run, renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert paths.verdict == "INCOMPLETE"
    assert _banner(html) == "INCOMPLETE"
    assert "no start event in events.jsonl" in html
    assert "no [acceptance] limits in the config" in html
    assert _strict_json(paths.summary)["runs"][0]["run_id"] == "bare-1"


def test_partial_results_without_arrays(base_results, tmp_path, run_factory) -> None:
    sections = {"scurve": base_results["scurve"]}
    paths = write_report(
        run_factory(tmp_path / "r", result_sections=sections, arrays=False), renders=False
    )
    html = paths.html.read_text(encoding="utf-8")
    assert paths.verdict == "INCOMPLETE"
    assert "no usable S-curve arrays" in html
    summary = _strict_json(paths.summary)
    by_key = {c["key"]: c["verdict"] for c in summary["checks"]}
    assert by_key == {
        "scurve_rms_max_px": "PASS",
        "focal_error_max_um": "MISSING",
        "holdout_rms_max_px": "MISSING",
        "angular_distance_max_arcsec": "MISSING",
    }


def test_failed_analysis_and_failed_run_are_shown(base_results, tmp_path, run_factory) -> None:
    sections = base_results
    trace = "Traceback (most recent call last):\n  File <x>\nValueError: too few"
    sections["distortion"] = {
        "error": {"type": "ValueError", "message": "only 2 control points", "traceback": trace}
    }
    run = run_factory(
        tmp_path / "r",
        status="failed",
        message="stage error 5: limit switch",
        arrays=False,
        result_sections=sections,
    )
    paths = write_report(run, renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert paths.verdict == "INCOMPLETE"
    assert "analysis failed: ValueError: only 2 control points" in html
    assert "<pre>Traceback (most recent call last):\n  File &lt;x&gt;" in html
    assert "stage error 5: limit switch" in html
    assert "failed" in _strict_json(paths.summary)["runs"][0]["status"]


def test_fail_wins_over_incomplete(base_results, tmp_path, run_factory) -> None:
    sections = _changed(base_results, scurve__algorithms__resampling__rms_y_px=0.5)
    run = run_factory(tmp_path / "r", status="aborted", result_sections=sections, arrays=False)
    assert write_report(run, renders=False).verdict == "FAIL"


def test_focal_limit_without_truth_is_not_applicable(base_results, tmp_path, run_factory) -> None:
    sections = base_results
    del sections["distortion"]["truth"]
    paths = write_report(
        run_factory(tmp_path / "r", result_sections=sections, arrays=False), renders=False
    )
    checks = {c["key"]: c for c in _strict_json(paths.summary)["checks"]}
    assert checks["focal_error_max_um"]["verdict"] == "N/A"
    assert paths.verdict == "PASS"


@pytest.mark.parametrize(
    ("config", "verdict"),
    [
        ("[acceptance]\nscurve_rms_maxpx = 0.01\nholdout_rms_max_px = 0.05\n", "INCOMPLETE"),
        ('[acceptance]\nholdout_rms_max_px = "small"\n', "INCOMPLETE"),
        ("[acceptance\nbroken toml", "INCOMPLETE"),
        ("", "INCOMPLETE"),
    ],
)
def test_bad_or_absent_limits_never_pass(tmp_path, run_factory, config, verdict) -> None:
    paths = write_report(run_factory(tmp_path / "r", config=config, arrays=False), renders=False)
    assert paths.verdict == verdict


def test_torn_events_and_no_stop_event(tmp_path, run_factory) -> None:
    run = run_factory(tmp_path / "r", arrays=False)
    (run / "events.jsonl").write_text('{"event": "start"}\n{"event": "step", "ind')
    paths = write_report(run, renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert paths.verdict == "INCOMPLETE"
    assert "no stop event" in html
    assert "1 line(s) are not JSON" in html


def test_files_outside_the_run_are_refused(tmp_path, run_factory) -> None:
    run = run_factory(tmp_path / "r")
    secret = tmp_path / "outside.json"
    secret.write_text(json.dumps({"scurve": {"error": "SECRET-CONTENT"}}))
    (run / "results.json").unlink()
    (run / "results.json").symlink_to(secret)
    outside_npz = tmp_path / "outside.npz"
    (run / "results/scurve.npz").rename(outside_npz)
    (run / "results/scurve.npz").symlink_to(outside_npz)
    paths = write_report(run, renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert "SECRET-CONTENT" not in html
    assert "results.json: refused, it points outside the run directory" in html
    assert "results/scurve.npz: refused, it points outside the run directory" in html


def test_pickled_arrays_are_not_loaded(tmp_path, run_factory) -> None:
    run = run_factory(tmp_path / "r")
    np.savez(run / "results/scurve.npz", true_offset_px=np.array([{"a": 1}], dtype=object))
    paths = write_report(run, renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert "results/scurve.npz: unreadable" in html
    assert "scurve" not in paths.plots


def test_non_finite_results_give_strict_json(base_results, tmp_path, run_factory) -> None:
    sections = _changed(base_results, distortion__residual_rms_px=float("nan"))
    run = run_factory(tmp_path / "r", result_sections=sections, arrays=False)
    summary = _strict_json(write_report(run, renders=False).summary)
    assert summary["runs"][0]["key_figures"]["distortion"]["residual_rms_px"] is None


def test_parent_run_with_sub_runs_makes_one_report(base_results, tmp_path, run_factory) -> None:
    parent = tmp_path / "full"
    full = base_results
    for name in ("reference-psf", "scurve", "distortion"):
        run_factory(parent / name, result_sections={name: full[name]}, procedure=name, config="")
    parent_results = {}
    run_factory(parent, result_sections=parent_results, arrays=False, procedure="full")
    paths = write_report(parent, renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert paths.verdict == "PASS"
    assert set(paths.plots) == {
        "reference-psf_epsf",
        "scurve_scurve",
        "distortion_distortion",
        "distortion_residuals",
    }
    summary = _strict_json(paths.summary)
    assert [r["procedure"] for r in summary["runs"]] == [
        "full",
        "distortion",
        "reference-psf",
        "scurve",
    ]
    assert {c["run"] for c in summary["checks"]} == {"run-scurve", "run-distortion"}
    assert html.count("<h2") >= 6


def test_sub_run_failure_makes_the_whole_report_incomplete(
    base_results, tmp_path, run_factory
) -> None:
    parent = tmp_path / "full"
    full = base_results
    run_factory(parent / "a", result_sections={"scurve": full["scurve"]}, arrays=False)
    run_factory(
        parent / "b",
        result_sections={"distortion": full["distortion"]},
        arrays=False,
        status="aborted",
        message="operator pressed Ctrl-C",
    )
    paths = write_report(parent, tmp_path / "out", renders=False)
    assert paths.out_dir == tmp_path / "out"
    assert paths.verdict == "INCOMPLETE"
    assert "operator pressed Ctrl-C" in paths.html.read_text(encoding="utf-8")


def test_not_a_run_directory(tmp_path: Path) -> None:
    with pytest.raises(RunFileError, match="no run.json"):
        write_report(tmp_path)
    with pytest.raises(RunFileError, match="not a directory"):
        write_report(tmp_path / "absent")


def test_index_links_reports_relatively(base_results, tmp_path, run_factory) -> None:
    good = write_report(run_factory(tmp_path / "a" / "good", arrays=False), renders=False)
    sections = _changed(base_results, distortion__holdout_rms_px=1.0)
    bad_run = run_factory(tmp_path / "b" / "<bad>", result_sections=sections, arrays=False)
    bad = write_report(bad_run, renders=False)
    index = write_index([good, bad.html], tmp_path / "index.html")
    html = index.read_text(encoding="utf-8")
    hrefs = re.findall(r'href="([^"]+)"', html)
    assert hrefs == ["a/good/report/index.html", "b/&lt;bad&gt;/report/index.html"]
    assert ">PASS<" in html and ">FAIL<" in html
    assert "<bad>" not in html


def test_fmt_and_safe_stem() -> None:
    assert fmt(None) == fmt(float("nan")) == fmt("") == "—"
    assert fmt(51.50312) == "51.5031"
    assert fmt([3.5, 2.0]) == "(3.5, 2)"
    assert fmt(True) == "yes"
    assert safe_stem("../../etc/passwd") == "etc_passwd"
    assert safe_stem("..") == "x"


def test_limits_for_other_procedures_do_not_apply(base_results, tmp_path, run_factory) -> None:
    sections = {"reference-psf": base_results["reference-psf"]}
    run = run_factory(
        tmp_path / "r", result_sections=sections, procedure="reference-psf", arrays=False
    )
    meta = json.loads((run / "run.json").read_text())
    meta["procedure"] = {"name": "reference-psf", "class": "procedures.X", "title": "<ePSF>"}
    (run / "run.json").write_text(json.dumps(meta))
    paths = write_report(run, renders=False)
    summary = _strict_json(paths.summary)
    assert {c["verdict"] for c in summary["checks"]} == {"N/A"}
    assert summary["runs"][0]["procedure"] == "reference-psf"
    assert paths.verdict == "INCOMPLETE"  # nothing checked: no PASS without a check
    assert "none of the acceptance limits could be checked" in summary["reasons"][0]


def test_the_report_knows_only_the_procedures_it_is_handed(base_results, tmp_path, run_factory):
    """Sections, arrays and limits come from the procedure classes, none from the report."""
    run = run_factory(tmp_path / "r", result_sections={"scurve": base_results["scurve"]})
    paths = _write_report(run, procedures=(), renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert "Centroid S-curves" not in html and "other results sections (not plotted)" in html
    summary = _strict_json(paths.summary)
    assert {c["key"]: c["verdict"] for c in summary["checks"]}["scurve_rms_max_px"] == "UNKNOWN"
    assert paths.plots == {}
    scurve_only = [cls for cls in BUILT_IN if cls.name == "scurve"]
    paths = _write_report(run, tmp_path / "again", procedures=scurve_only, renders=False)
    assert "Centroid S-curves" in paths.html.read_text(encoding="utf-8")
    assert set(paths.plots) == {"scurve"}
    verdicts = {c["key"]: c["verdict"] for c in _strict_json(paths.summary)["checks"]}
    assert verdicts["scurve_rms_max_px"] == "PASS"
    assert verdicts["focal_error_max_um"] == "UNKNOWN"  # declared by Distortion, not handed in
