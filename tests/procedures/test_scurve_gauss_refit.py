"""On the Cao bench the spot is undersampled (about 0.3 px): the gauss centroider refits the
frames whose width collapsed at a pixel edge, the run records how many, and the report says so
under the S-curve table (`GaussCentroider`, docs/study.md "Random error")."""

import json
import shutil

from procedures.registry import BUILT_IN
from procedures.scurve.results import ScurveResults
from station.report import write_report


def test_the_gauss_refits_are_counted_and_reported(sim_run, tmp_path):
    run_dir = sim_run("sim-cao2019", "scurve", "phase-tiny", algorithms=["gauss", "cog"])
    res = ScurveResults.from_json(json.loads((run_dir / "results.json").read_text())["scurve"])
    frames = res.positions * res.frames_per_position
    gauss, cog = res.algorithms["gauss"], res.algorithms["cog"]
    assert cog.constrained_fits is None  # cog never fixes a term
    assert 0 < gauss.constrained_fits < 0.2 * frames
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    report = write_report(copy, procedures=BUILT_IN, renders=False)
    html = report.html.read_text(encoding="utf-8")
    assert f"gauss: {gauss.constrained_fits} of {frames} frames fitted a width" in html
