"""The report as a certificate (issue 22 A): the summary first with every figure as value ± U,
no Python or numpy repr anywhere, the simulator's truth once, parameters left to the data with
their estimate, wide tables in scroll boxes, a print stylesheet, sky checks found beside the
calibration run, and the sign-off at the end."""

from __future__ import annotations

import html as html_lib
import json
import re
from pathlib import Path

import numpy as np
import pytest

from procedures.registry import BUILT_IN
from station.report import write_report as _write_report
from tests.report.conftest import make_run, results, sky_section


def write_report(run_dir, out_dir=None, **options):
    return _write_report(run_dir, out_dir, procedures=BUILT_IN, renders=False, **options)


REPR_ANYWHERE = ("{'", "[[", "np.float64(", "array(", "np.int64(")
REPR_CELLS = {"None", "True", "False", "nan", "NaN", "inf", "-inf"}


def _text(html: str) -> str:
    """The page without its embedded images (base64 can hold any pair of characters)."""
    return re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "data:", html)


def repr_problems(html: str) -> list[str]:
    """Every Python/numpy repr the page shows: patterns anywhere, bare reprs as table cells."""
    text = html_lib.unescape(_text(html))
    found = [pattern for pattern in REPR_ANYWHERE if pattern in text]
    cells = re.findall(r"<t[dh][^>]*>(.*?)</t[dh]>", _text(html), re.S)
    found += [f"cell {c!r}" for c in cells if html_lib.unescape(c).strip() in REPR_CELLS]
    return found


def _fixture_runs(tmp_path: Path) -> list[Path]:
    """The report fixtures of tests/report: a complete run, a full run with sub-runs, a failed
    analysis, an aborted run, a bare run, and runs with a single section each."""
    runs = [make_run(tmp_path / "good")]
    parent = tmp_path / "full"
    full = results()
    for name in ("reference-psf", "scurve", "distortion"):
        make_run(parent / name, result_sections={name: full[name]}, procedure=name, config="")
    runs.append(make_run(parent, result_sections={}, arrays=False, procedure="full"))
    failed = results()
    failed["distortion"] = {"error": {"type": "ValueError", "message": "only 2 points"}}
    runs.append(make_run(tmp_path / "failed", status="failed", result_sections=failed))
    runs.append(make_run(tmp_path / "aborted", status="aborted", message="Ctrl-C", arrays=False))
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "run.json").write_text(json.dumps({"run_id": "bare-1"}))
    runs.append(bare)
    for name in ("reference-psf", "scurve"):
        runs.append(
            make_run(tmp_path / name, result_sections={name: results()[name]}, procedure=name)
        )
    return runs


def test_no_python_or_numpy_repr_in_any_fixture_report(tmp_path):
    for run in _fixture_runs(tmp_path):
        html = write_report(run).html.read_text(encoding="utf-8")
        assert repr_problems(html) == [], run.name


def test_the_repr_check_catches_reprs():
    bad = "<table><tr><td>None</td><td>{'a': 1}</td><td>[[1, 2]]</td></tr></table>"
    assert repr_problems(bad) == ["{'", "[[", "cell 'None'"]
    assert repr_problems("<td>np.float64(1.0)</td><td>nan</td>") == ["np.float64(", "cell 'nan'"]


def test_summary_comes_first_with_figures_and_limits(good_run):
    html = write_report(good_run).html.read_text(encoding="utf-8")
    body = html[html.index("<body>") :]
    assert body.index('id="summary"') < body.index("<h2", body.index('id="summary"') + 40)
    summary = body[body.index('id="summary"') : body.index("</section>")]
    first_section = body.index("</section>")
    assert 'id="verdict"' in summary and "PASS" in summary
    assert "SN-0042" in summary  # the sensor's serial
    assert "calibrated products" in summary and "acceptance limits" in summary
    assert "focal length f" in summary and "principal point" in summary
    assert "S-curve systematic RMS x (resampling)" in summary
    assert "0.024" in summary  # the map's hold-out
    # the sections follow the summary, the appendices follow the sections, the sign-off is last
    assert first_section < body.index("Distortion and camera model")
    assert body.index("Distortion and camera model") < body.index('id="appendices"')
    assert body.index('id="appendices"') < body.index('id="signoff"')
    assert body.index('id="signoff"') > body.rindex("<details")


def test_value_with_u_and_a_note_when_u_exceeds_the_value(base_results, tmp_path):
    budget = {
        "quantity": "systematic_rms_x_px",
        "unit": "px",
        "value": 0.00338419,
        "expanded_uncertainty": 0.0107,
        "effective_dof": 6.20406e06,
        "contributions": [
            {"name": "stage accuracy", "standard_uncertainty": 0.0053},
            {"name": "centroid noise", "standard_uncertainty": 0.0004},
        ],
    }
    base_results["scurve"]["uncertainty"] = {
        "algorithms": {"resampling": {"systematic_rms_x_px": budget}}
    }
    run = make_run(tmp_path / "r", result_sections=base_results, arrays=False)
    html = html_lib.unescape(write_report(run).html.read_text(encoding="utf-8"))
    assert "0.003 ± 0.011 px" in html
    assert "> 1000" in html and "6.20406e+06" not in html
    assert "U is dominated by stage accuracy" in html
    summary_json = json.loads((run / "report" / "summary.json").read_text())
    assert summary_json["verdict"] in ("PASS", "INCOMPLETE")
    # display only: results.json keeps the full precision
    stored = json.loads((run / "results.json").read_text())
    assert stored["scurve"]["uncertainty"]["algorithms"]["resampling"]["systematic_rms_x_px"][
        "value"
    ] == pytest.approx(0.00338419, abs=0)


def test_simulator_truth_once_as_named_quantities_arrays_to_npz(tmp_path):
    parent = tmp_path / "full"
    full = results()
    for name in ("reference-psf", "scurve", "distortion"):
        make_run(parent / name, result_sections={name: full[name]}, procedure=name, config="")
    make_run(parent, result_sections={}, arrays=False, procedure="full")
    paths = write_report(parent)
    html = paths.html.read_text(encoding="utf-8")
    assert html.count("apodisation_edge_amplitude") == 1  # four runs, one truth
    # its table's caption and its two arrays, each named once by its key in the .npz
    assert html.count("platform_direction_grid") == 3
    assert "0.04598" not in html  # the array itself is never printed
    with np.load(paths.out_dir / "sim_truth.npz") as npz:
        assert npz["platform_direction_grid.directions"].shape == (60, 3)
    truth = html[html.index('id="truth"') :]
    assert "focal_mm" in truth and "mm" in truth and "51.5" in truth
    assert "in sim_truth.npz, key platform_direction_grid.directions" in truth


def test_parameters_left_to_the_data_show_their_estimate(good_run):
    html = write_report(good_run).html.read_text(encoding="utf-8")
    assert "estimated from the dark: 2.47 ADU" in html
    assert "estimated from the frames (photon transfer): 2.16 e-/ADU" in html
    assert "<td>0.0</td>" not in html and "none (empty)" in html


def test_tables_scroll_in_their_box_and_print_expands_them(good_run):
    html = write_report(good_run).html.read_text(encoding="utf-8")
    assert html.count("<table") == html.count('<div class="table-scroll"><table')
    assert ".table-scroll{overflow-x:auto" in html
    media = html[html.index("@media print") :]
    assert "break-inside:avoid" in media and "overflow:visible" in media
    assert "details" in media
    assert "http://" not in html and "https://" not in html and "<script" not in html


def test_appendices_are_collapsed_details(good_run):
    html = write_report(good_run).html.read_text(encoding="utf-8")
    appendices = html[html.index('id="appendices"') : html.index('id="signoff"')]
    titles = re.findall(r'<details class="appendix"[^>]*><summary>(.*?)</summary>', appendices)
    for expected in (
        "Camera model comparison and identifiability",
        "uncertainty budgets line by line",
        "Parameters",
        "Configuration",
        "Software versions",
        "Simulated bench: the simulator",
    ):
        assert any(expected in t for t in titles), expected
    assert "<details open" not in html


def test_sign_off_block_at_the_end(good_run):
    html = write_report(good_run).html.read_text(encoding="utf-8")
    signoff = html[html.index('id="signoff"') :]
    for item in ("name", "role", "date", "signature", "operator", "reviewer"):
        assert f">{item}<" in signoff
    assert "2025-01-01 12:00:00 UTC" in signoff


def test_model_comparison_shows_standard_errors_and_the_tie(base_results, tmp_path):
    section = base_results["distortion"]
    section["models"]["partition"] = {
        "holdout_rms_px": 0.023988,
        "holdout_sigma_px": 0.0012,
        "residual_rms_px": 0.02,
        "n_params": 18,
    }
    section["models"]["brown"]["holdout_sigma_px"] = 0.0012
    section["models"]["brown"]["n_params"] = 12
    section["model_selection"] = {
        "rule": "fewest parameters among the tied",
        "equally_good_sigmas": 2.0,
        "lowest_holdout": "partition",
        "tie_limit_px": 0.026388,
        "tied": ["partition", "brown"],
        "chosen": "brown",
        "model_stated": False,
    }
    run = make_run(tmp_path / "r", result_sections=base_results, arrays=False)
    html = html_lib.unescape(write_report(run).html.read_text(encoding="utf-8"))
    assert "hold-out RMS ± 1 standard error" in html and "0.0240 ± 0.0012 px" in html
    assert "chosen, tied" in html and "lowest hold-out, tied" in html
    assert "fewest parameters among the 2 models tied with the best hold-out" in html


def _sky_run(folder: Path, name: str, calibration: str | None, rms: dict | None) -> Path:
    run = folder / name
    run.mkdir(parents=True)
    meta = {"run_id": name, "procedure": "sky"}
    if calibration is not None:
        meta["calibration_run"] = calibration
    (run / "run.json").write_text(json.dumps(meta))
    sky = sky_section(rms) if rms is not None else {"error": "no stars"}
    (run / "results.json").write_text(json.dumps({"sky": sky}))
    return run


def test_sky_runs_beside_the_calibration_are_found(base_results, tmp_path):
    out = tmp_path / "runs"
    sections = {"distortion": base_results["distortion"]}
    calibration = make_run(out / "cal", result_sections=sections, procedure="distortion")
    rms = {"calibrated": 1.234, "classic": 9.87, "self_calibrated": 1.01}
    _sky_run(out, "sky-mine", str(calibration), rms)
    _sky_run(out, "sky-relative", "cal", {"calibrated": 2.5})
    _sky_run(out, "sky-other", str(out / "another-cal"), {"calibrated": 99.0})
    _sky_run(out, "sky-failed", str(calibration), None)
    _sky_run(out, "sky-unrecorded", None, {"calibrated": 98.0})
    # a section not of the sky results' layout (keys missing) is not read
    foreign = _sky_run(out, "sky-foreign", str(calibration), {"calibrated": 97.0})
    (foreign / "results.json").write_text(json.dumps({"sky": {"residual_rms_arcsec": {}}}))
    broken = out / "sky-broken"
    broken.mkdir()
    (broken / "run.json").write_text("{not json")
    (broken / "results.json").write_text("[1, 2")
    paths = write_report(calibration)
    html = html_lib.unescape(paths.html.read_text(encoding="utf-8"))
    summary = re.sub("<[^>]+>", "", html[html.index('id="summary"') : html.index("</section>")])
    assert "calibrated 1.23 arcsec; classic 9.87 arcsec; self-calibrated 1.01 arcsec" in summary
    assert "sky run sky-mine" in summary and "sky run sky-relative" in summary
    assert "99" not in summary and "98" not in summary and "sky-failed" not in summary
    assert "sky-foreign" not in summary
    found = json.loads(paths.summary.read_text())["sky_checks"]
    assert sorted(c["run"] for c in found) == ["sky-mine", "sky-relative"]


def test_sky_run_beside_a_full_run_is_found_by_its_parameter(base_results, tmp_path):
    # `station sky` records the calibration as its parameter and in results.sky.calibration;
    # the calibration is the distortion part of a full run, the sky run sits beside the full run
    out = tmp_path / "demo"
    full = out / "he"
    full.mkdir(parents=True)
    (full / "full.json").write_text("{}")
    sections = {"distortion": base_results["distortion"]}
    calibration = make_run(full / "02-distortion", result_sections=sections, procedure="distortion")
    sky = out / "he-sky"
    sky.mkdir()
    meta = {
        "run_id": "he-sky",
        "procedure": "sky",
        "params": {"calibration": {"value": str(calibration)}},
    }
    (sky / "run.json").write_text(json.dumps(meta))
    rms = {"calibrated": 0.625, "classic": 27.1, "self_calibrated": 0.673}
    results = {"sky": sky_section(rms, str(calibration))}
    (sky / "results.json").write_text(json.dumps(results))
    found = json.loads(write_report(calibration).summary.read_text())["sky_checks"]
    assert [c["run"] for c in found] == ["he-sky"]


def test_no_sky_run_is_said_so(good_run):
    html = write_report(good_run).html.read_text(encoding="utf-8")
    assert "no sky check found beside this calibration" in html
