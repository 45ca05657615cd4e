"""`station run` (dry run, refusals, a real run, exit codes), `runs`, `analyze`, `report`,
`procedures`."""

from __future__ import annotations

import json
import shutil
import textwrap

from procedures.registry import PROCEDURES

from .conftest import CAO, runs_row, station


def _events(run_dir):
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def _tight_config(tmp_path):
    path = tmp_path / "tight.toml"
    text = CAO.read_text()
    assert "X = [-5.0, 5.0]" in text
    path.write_text(text.replace("X = [-5.0, 5.0]", "X = [-0.001, 0.001]"))
    return path


# ------------------------------------------------------------------ plans, before anything moves


def test_dry_run_prints_the_plan_and_creates_no_run(tmp_path):
    out = tmp_path / "runs"
    result = station("run", "reference-psf", "--config", CAO, "--out", out, "--dry-run")
    assert result.exit_code == 0, result.output
    # locate + dark + 4 x 4 grid; 1 + 20 dark + 16 x 20 frames
    assert "reference-psf: 18 steps, 341 frames, about " in result.output
    assert " s" in result.output.split("about ")[1]
    assert not out.exists()


def test_dry_run_lists_poses_outside_the_limits_and_exits_2(tmp_path):
    out = tmp_path / "runs"
    result = station(
        "run", "reference-psf", "--config", _tight_config(tmp_path), "--out", out, "--dry-run"
    )
    assert result.exit_code == 2
    assert "12 problem(s)" in result.output
    assert "X = 0.005 mm is outside the limits [-0.001, 0.001]" in result.stderr
    assert not out.exists()


def test_a_plan_outside_the_limits_is_refused_before_anything_moves(tmp_path):
    out = tmp_path / "runs"
    result = station(
        "run", "reference-psf", "--config", _tight_config(tmp_path), "--out", out,
        "-p", "frames_per_position=2", "--progress", "plain",
    )  # fmt: skip
    assert result.exit_code == 2
    assert "step 3 (grid 0,0): X = 0.005 mm is outside the limits" in result.stderr
    assert "[1/18]" not in result.output  # no step started
    assert not out.exists()  # no run directory, nothing recorded


def test_bad_parameters_are_refused_before_the_bench_opens(tmp_path):
    out = tmp_path / "runs"
    result = station("run", "reference-psf", "--config", CAO, "--out", out,
                     "-p", "frames_per_position=0", "-p", "nope=1")  # fmt: skip
    assert result.exit_code == 2
    assert "frames_per_position" in result.stderr
    result = station("run", "scurve", "--config", CAO, "--out", out, "-p", "algorithms=cog,bogus")
    assert result.exit_code == 2
    assert "unknown centroid algorithm 'bogus'" in result.stderr
    result = station(
        "run", "scurve", "--config", CAO, "--out", out, "--reference", tmp_path / "no-such-run"
    )
    assert result.exit_code == 2
    assert "no-such-run is not a run directory" in result.stderr
    assert not out.exists()
    result = station("run", "nonesuch", "--config", CAO, "--out", out)
    assert result.exit_code == 2 and "unknown" in result.stderr


def test_resume_of_a_folder_that_is_not_a_run_is_a_clear_error(tmp_path):
    result = station("run", "scurve", "--resume", tmp_path / "nothere")
    assert result.exit_code == 1
    assert "no config.toml found" in result.stderr
    assert "Traceback" not in result.output


# ------------------------------------------------------------------ a run, listed, analysed


def test_reference_run_succeeds_and_prints_its_directory(reference_run):
    result, run_dir = reference_run
    assert f"run directory: {run_dir}" in result.output
    assert "[18/18]" in result.output  # plain progress, one line per step
    assert "success: 18 steps done; analysis written" in result.output
    assert [e["status"] for e in _events(run_dir) if e["event"] == "stop"] == ["success"]
    assert (run_dir / "report" / "index.html").stat().st_size > 0  # written at the end


def test_runs_lists_the_run_as_success(reference_run):
    _, run_dir = reference_run
    result = station("runs", run_dir.parent)
    assert result.exit_code == 0, result.output
    cells = runs_row(result.output, run_dir.name)
    assert cells[2:5] == ["reference-psf", "success", "18"]


def test_analyze_logs_its_outcome_and_runs_shows_it_over_the_stop_record(reference_run, tmp_path):
    _, original = reference_run
    runs_dir = tmp_path / "runs"
    run_dir = runs_dir / original.name
    shutil.copytree(original, run_dir)
    results_file = run_dir / "results.json"
    before = json.loads(results_file.read_text())
    # lose grid step 10: the unbroken run of stored steps is then 1..9, the grid is incomplete
    (run_dir / "steps" / "000010.npz").unlink()
    result = station("analyze", run_dir, "--no-report")
    assert result.exit_code == 1
    assert result.stderr.startswith("error: ")
    assert "Traceback" not in result.output
    last = _events(run_dir)[-1]
    assert last["event"] == "analysis" and last["ok"] is False
    # the valid results stay; the failure is recorded beside them
    assert json.loads(results_file.read_text()) == before
    (failure,) = (run_dir / "results").glob("failed-*.json")
    assert "000010.npz" in json.loads(failure.read_text())["error"]["message"]
    message = runs_row(station("runs", runs_dir).output, original.name)[6]
    assert message.startswith("18 steps done; re-analysed ") and ": failed: " in message

    shutil.copy(original / "steps" / "000010.npz", run_dir / "steps" / "000010.npz")
    result = station("analyze", run_dir, "--no-report")
    assert result.exit_code == 0, result.output
    assert f"results written to {results_file}" in result.output
    assert json.loads(results_file.read_text()) == before  # same raw data, same results
    last = _events(run_dir)[-1]
    assert last["event"] == "analysis" and last["ok"] is True
    message = runs_row(station("runs", runs_dir).output, original.name)[6]
    assert message.startswith("18 steps done; re-analysed ") and message.endswith(": ok")
    assert "failed" not in message

    result = station("report", run_dir)
    assert result.exit_code == 0, result.output
    html = run_dir / "report" / "index.html"
    assert f"report: {html}" in result.output
    assert html.stat().st_size > 0


def test_analyze_refuses_an_unknown_parameter_without_touching_the_results(reference_run, tmp_path):
    _, original = reference_run
    run_dir = tmp_path / original.name
    shutil.copytree(original, run_dir)
    before = (run_dir / "results.json").read_text()
    result = station("analyze", run_dir, "-p", "algorithm=cog")
    assert result.exit_code == 2
    assert "algorithm: unknown parameter of reference-psf" in result.stderr
    assert (run_dir / "results.json").read_text() == before
    assert _events(run_dir)[-1]["event"] == "stop"


# ------------------------------------------------------------------ exit codes of a failed run


def test_a_run_that_fails_exits_1_with_its_message(tmp_path):
    procedure = tmp_path / "breaks.py"
    procedure.write_text(
        textwrap.dedent(
            """
            from procedures.base import Param, Procedure
            from procedures.steps import Acquire


            class Breaks(Procedure):
                name = "breaks"
                title = "fails after its first step"
                frames = Param(1, minimum=1, maximum=10, unit="frames")

                def plan(self, bench):
                    record = yield Acquire("dark", pose=None, frames=self.frames,
                                           shutter_open=False)
                    if record is not None:  # a live run, not the dry walk
                        raise RuntimeError("deliberate failure after step 1")
                    yield Acquire("dark 2", pose=None, frames=1, shutter_open=False)

                def analyze(self, run):
                    return {}
            """
        )
    )
    out = tmp_path / "runs"
    result = station("run", procedure, "--config", CAO, "--out", out, "--name", "b",
                     "--progress", "quiet", "--no-report")  # fmt: skip
    assert result.exit_code == 1
    assert "ended failed" in result.stderr
    assert "RuntimeError: deliberate failure after step 1" in result.stderr
    cells = runs_row(station("runs", out).output, "b")
    assert cells[2:5] == ["breaks", "failed", "1"]


# ------------------------------------------------------------------ procedures


def test_procedures_lists_every_builtin_with_its_params():
    result = station("procedures")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    for name, cls in PROCEDURES.items():
        header = next(i for i, line in enumerate(lines) if line.startswith(f"{name}: "))
        listed = set()
        for line in lines[header + 1 :]:
            if not line.startswith("  "):
                break
            listed.add(line.split("=")[0].strip())
        assert listed == set(cls.params()), name
    assert {"reference-psf", "scurve", "distortion"} <= set(PROCEDURES)
    assert any(line.startswith("full: ") for line in lines)


def test_a_procedure_on_the_wrong_mount_is_refused_before_anything_moves(tmp_path):
    result = station(
        "run",
        "distortion",
        "--config",
        CAO,
        "--out",
        str(tmp_path),
        "--dry-run",
    )
    assert result.exit_code == 2
    assert "needs the sensor mount" in result.stderr
    assert "Traceback" not in result.output
