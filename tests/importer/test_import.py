"""`station import`: round trips of simulated runs through exported frames + poses CSV, and the
errors a lab's bad input must give (file and line named, nothing written)."""

from __future__ import annotations

import csv
import json
import math
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from procedures.registry import PROCEDURES
from station.app.cli import main
from station.app.frame_export import export_run_frames
from station.app.importer import group_steps, import_run, read_poses
from station.app.presets import cli_args, preset
from station.app.runner import run_single
from station.config import load_config, load_config_dict
from station.errors import ConfigError, RunFileError
from station.runfile import Run

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
CAO = CONFIGS / "sim-cao2019.toml"
SCURVE_PARAMS = preset("scurve", "grid-four")
# a small phase scan on the noise-free bench, the noise model stated
PHASE_PARAMS = preset("scurve", "phase-noise-stated")


def _section(run_dir: Path, name: str) -> dict:
    section = json.loads((Path(run_dir) / "results.json").read_text())[name]
    assert "error" not in section, section
    return section


def _assert_close(a, b, path: str = "") -> None:
    """Same structure, numbers equal to 1e-9 (relative or absolute), everything else equal."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), f"{path}: keys {sorted(a)}"
        for key in a:
            _assert_close(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: lengths differ"
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_close(x, y, f"{path}[{k}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert isinstance(b, (int, float)), f"{path}: {a!r} vs {b!r}"
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9) or (
            math.isnan(a) and math.isnan(b)
        ), f"{path}: {a!r} vs {b!r}"
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def _without_truth(section: dict) -> dict:
    """The section without what differs by design between a run and its import: the truth
    (an import has none) and the equipment identities (an import names its pose file)."""
    out = {key: value for key, value in section.items() if key != "truth"}
    if isinstance(out.get("uncertainty"), dict):
        out["uncertainty"] = {k: v for k, v in out["uncertainty"].items() if k != "equipment"}
    return out


@pytest.fixture(scope="module")
def originals(reference_run, sim_run):
    """The shared reduced reference-psf run (conftest) and an scurve run that uses it."""
    scurve = sim_run("sim-cao2019", "scurve", "grid-four", **{"reference.run": reference_run})
    return {"ref": reference_run, "scurve": scurve}


@pytest.fixture(scope="module")
def imported_reference(originals, reference_params, tmp_path_factory):
    """The original reference run exported (TIFF, FITS and .npy frames) and imported again."""
    base = tmp_path_factory.mktemp("roundtrip")
    formats = ("tiff", "fits", "npy")
    poses = export_run_frames(
        originals["ref"], base / "frames", file_format=lambda r: formats[r.index % 3]
    )
    outcome = import_run(
        base / "frames",
        poses,
        base / "frames" / "config.toml",
        base / "ref-imported",
        "reference-psf",
        reference_params,
        report=False,
    )
    return outcome


def test_reference_round_trip_gives_the_same_results(originals, imported_reference):
    outcome = imported_reference
    assert outcome.analysis_error is None
    assert (outcome.n_steps, outcome.n_frames) == (18, 1 + 3 + 16 * 3)
    original = _section(originals["ref"], "reference-psf")
    imported = _section(outcome.run_dir, "reference-psf")
    assert "truth" in original and "truth" not in imported
    _assert_close(_without_truth(original), _without_truth(imported))
    a, b = Run.open(originals["ref"]), Run.open(outcome.run_dir)
    # bit-exact: the analysis of identical frames on one machine: exact by design
    np.testing.assert_array_equal(
        a.load_array("reference_epsf")["samples"], b.load_array("reference_epsf")["samples"]
    )
    for step_a, step_b in zip(a.steps(), b.steps(), strict=True):
        assert step_b.frames.dtype == np.uint16
        # bit-exact: import round trip of integer frames and timestamps: exact
        np.testing.assert_array_equal(step_a.frames, step_b.frames)
        assert (step_a.label, step_a.meta, step_a.roi) == (step_b.label, step_b.meta, step_b.roi)
        assert step_a.pose_readback == step_b.pose_readback
        assert step_a.exposure_ms == step_b.exposure_ms
        assert step_b.collimator.get("intensity") == step_a.collimator.get("intensity")
        np.testing.assert_array_equal(step_a.timestamps_s, step_b.timestamps_s)
        assert "truth_x_px" not in step_b.camera_meta
    lit = [s for s in b.steps() if s.meta["role"] == "grid"]
    assert all(s.collimator["intensity"] > 0 for s in lit)  # the lamp monitor came along
    registration = imported["offset_registration"]
    assert registration["relative_flux_source"] == "collimator read-back intensity"


def test_imported_run_header_and_events(imported_reference):
    run = Run.open(imported_reference.run_dir)
    assert run.status() == "success"
    header = run.header
    assert header["procedure"]["name"] == "reference-psf"
    assert header["params"]["frames_per_position"] == {"value": 3, "unit": "frames"}
    assert header["params"]["steps_per_pixel"]["value"] == 4  # defaults filled in by the Params
    assert "truth" not in header
    source = header["imported_from"]
    assert Path(source["poses_csv"]).name == "poses.csv"
    assert Path(source["frames_dir"]).is_dir()
    assert header["bench"]["imported"] is True
    assert load_config(CAO).to_toml() == run.config_text()
    kinds = [e["event"] for e in run.events()]
    assert kinds[0] == "start" and kinds[-1] == "stop"
    assert kinds.count("step") == kinds.count("checkpoint") == 18
    assert "analysis" in kinds
    assert run.last_stop()["status"] == "success"


def test_scurve_round_trip_through_the_cli(originals, imported_reference, tmp_path):
    poses = export_run_frames(originals["scurve"], tmp_path / "frames")
    out = tmp_path / "sc-imported"
    args = ["import", "--frames", str(tmp_path / "frames"), "--poses", str(poses)]
    args += ["--config", str(CAO), "--out", str(out), "--procedure", "scurve"]
    args += cli_args({**SCURVE_PARAMS, "reference.run": imported_reference.run_dir})
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "results written" in result.output
    original = _without_truth(_section(originals["scurve"], "scurve"))
    _assert_close(original, _without_truth(_section(out, "scurve")))
    assert (out / "report" / "index.html").is_file()

    (out / "results.json").unlink()
    result = CliRunner().invoke(main, ["analyze", str(out), "--no-report"])
    assert result.exit_code == 0, result.output
    _assert_close(original, _without_truth(_section(out, "scurve")))


@pytest.fixture(scope="module")
def phase_original(tmp_path_factory):
    """A phase-scan S-curve run with its own reference grid, noise off, noise stated."""
    data = tomllib.loads(CAO.read_text(encoding="utf-8"))
    data["sim"]["detector"]["noise"] = False
    return run_single(
        "scurve",
        load_config_dict(data, "sim-cao2019"),
        tmp_path_factory.mktemp("phase"),
        PHASE_PARAMS,
        name="phase",
        progress_mode="quiet",
        report=False,
    )


def test_phase_scan_round_trip_keeps_the_visits_and_the_results(phase_original, tmp_path):
    poses = export_run_frames(phase_original, tmp_path / "frames")
    with poses.open(newline="") as stream:
        header = next(csv.reader(stream))
    assert {"scan_i", "scan_j", "visit_x_px", "visit_y_px"} <= set(header)
    out = tmp_path / "phase-imported"
    args = ["import", "--frames", str(tmp_path / "frames"), "--poses", str(poses), "--config"]
    args += [str(tmp_path / "frames" / "config.toml"), "--out", str(out), "--procedure", "scurve"]
    args += ["--no-report"]
    args += cli_args(PHASE_PARAMS)
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    original, imported = _section(phase_original, "scurve"), _section(out, "scurve")
    assert original["scan"] == imported["scan"] == "phase"
    assert imported["phase"] == original["phase"]
    assert imported["phase"]["nodes"] == 16 and imported["phase"]["visits_per_node"] == 4
    for name in ("resampling", "epsf_model"):
        for key in ("rms_x_px", "rms_y_px"):
            a, b = original["algorithms"][name][key], imported["algorithms"][name][key]
            assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (name, key, a, b)
    _assert_close(_without_truth(original), _without_truth(imported))
    scan_a = [s for s in Run.open(phase_original).steps() if s.meta["role"] == "scan"]
    scan_b = [s for s in Run.open(out).steps() if s.meta["role"] == "scan"]
    assert [s.meta for s in scan_a] == [s.meta for s in scan_b]
    assert all(isinstance(v, int) for s in scan_b for v in (*s.meta["scan"], *s.meta["visit"]))


# ---------------------------------------------------------------- bad input
def _frame(value: int = 100, shape=(9, 9), dtype=np.uint16) -> np.ndarray:
    frame = np.full(shape, value, dtype=dtype)
    frame[shape[0] // 2, shape[1] // 2] = value + (1000 if dtype == np.uint16 else 100)
    return frame


def _write_csv(path: Path, rows: list[dict], columns: list[str] | None = None) -> Path:
    columns = columns or list(rows[0])
    with path.open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path


@pytest.fixture
def lab(tmp_path):
    """A small valid recording: a locate frame, two darks, two grid frames."""
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ("locate.npy", "d0.npy", "d1.npy", "g0.npy", "g1.npy"):
        np.save(frames / name, _frame())
    grid = {"spot_offset_x_px": "-0.5", "spot_offset_y_px": "-0.5"}
    grid |= {"star_x_px": "128", "star_y_px": "128", "col0": "124", "row0": "124"}
    rows = [
        {"file": "locate.npy", "role": "locate"},
        {"file": "d0.npy", "role": "dark", "col0": "124", "row0": "124"},
        {"file": "d1.npy", "role": "dark", "col0": "124", "row0": "124"},
        {"file": "g0.npy", "role": "grid", "X": "0.005", "Y": "0.005", **grid},
        {"file": "g1.npy", "role": "grid", "X": "0.005", "Y": "0.005", **grid},
    ]
    columns = ["file", "X", "Y", "role", "col0", "row0", *grid]
    columns = list(dict.fromkeys(columns))
    return {"dir": frames, "rows": rows, "columns": columns, "out": tmp_path / "run"}


def _import(lab, rows=None, columns=None, procedure="reference-psf", values=None):
    poses = _write_csv(lab["dir"] / "poses.csv", rows or lab["rows"], columns or lab["columns"])
    return import_run(lab["dir"], poses, CAO, lab["out"], procedure, values, report=False)


def test_rows_group_into_steps_by_pose_and_role(lab):
    poses = _write_csv(lab["dir"] / "poses.csv", lab["rows"], lab["columns"])
    groups = group_steps(read_poses(poses, lab["dir"]), poses)
    assert [(g.label, g.role, len(g.rows)) for g in groups] == [
        ("locate 0", "locate", 1),
        ("dark 0", "dark", 2),
        ("grid 0", "grid", 2),
    ]
    assert groups[2].pose == {"X": 0.005, "Y": 0.005, "Z": 0.0, "U": 0.0, "V": 0.0, "W": 0.0}
    assert groups[2].meta == {"spot_offset_px": [-0.5, -0.5], "star_px": [128.0, 128.0]}
    rows = [dict(r) for r in lab["rows"]]
    rows[4]["X"] = "0.0075"  # another pose: another step
    poses = _write_csv(lab["dir"] / "poses.csv", rows, lab["columns"])
    assert len(group_steps(read_poses(poses, lab["dir"]), poses)) == 4


def test_unknown_column_names_the_header_line(lab):
    rows = [{**{k: v for k, v in r.items() if k != "role"}, "rol": r["role"]} for r in lab["rows"]]
    columns = [("rol" if c == "role" else c) for c in lab["columns"]]
    with pytest.raises(RunFileError, match=r"poses.csv line 1: .*unknown columns \['rol'\]"):
        _import(lab, rows, columns)
    assert not lab["out"].exists()


def test_bad_cells_are_all_reported_with_their_lines(lab):
    rows = [dict(r) for r in lab["rows"]]
    rows[1]["X"] = "0,5"
    rows[3]["col0"] = "-3"
    with pytest.raises(RunFileError) as info:
        _import(lab, rows)
    message = str(info.value)
    assert "line 3: column X: '0,5' is not a number" in message
    assert "line 5: column col0: -3 is below 0" in message
    assert not lab["out"].exists()


def test_lamp_intensity_must_be_positive_and_shared_by_a_step(lab):
    rows = [dict(r) for r in lab["rows"]]
    columns = [*lab["columns"], "intensity"]
    rows[3]["intensity"], rows[4]["intensity"] = "0.8", "0.79"
    with pytest.raises(RunFileError, match=r"line 6: intensity 0.79 differs from 0.8"):
        _import(lab, rows, columns)
    rows[4]["intensity"] = "-1"
    with pytest.raises(RunFileError, match=r"line 6: column intensity: must be > 0"):
        _import(lab, rows, columns)
    rows[4]["intensity"] = "0.8"
    outcome = _import(lab, rows, columns)  # one grid image: imported, not analysable
    assert "a reference needs an M x M grid with M >= 2" in outcome.analysis_error
    grid = [s for s in Run.open(lab["out"]).steps() if s.meta["role"] == "grid"]
    assert grid[0].collimator == {"shutter_open": True, "intensity": 0.8}


def test_missing_frame_file_names_file_and_line(lab):
    (lab["dir"] / "g1.npy").unlink()
    with pytest.raises(RunFileError, match=r"line 6: column file: frame file .*g1.npy not found"):
        _import(lab)
    assert not lab["out"].exists()


def test_eight_bit_image_is_refused(lab):
    cv2.imwrite(str(lab["dir"] / "g0.tif"), _frame(dtype=np.uint8, value=10))
    rows = [dict(r) for r in lab["rows"]]
    rows[3]["file"] = "g0.tif"
    with pytest.raises(RunFileError, match=r"line 5: frame file .*g0.tif holds uint8 .*16-bit"):
        _import(lab, rows)
    assert not lab["out"].exists()


def test_mixed_window_sizes_within_a_step_are_refused(lab):
    np.save(lab["dir"] / "d1.npy", _frame(shape=(11, 11)))
    with pytest.raises(RunFileError, match=r"line 4: frame d1.npy is 11x11 px.*line 3 with 9x9"):
        _import(lab)
    assert not lab["out"].exists()


def test_role_the_procedure_does_not_know(lab):
    rows = [dict(r) for r in lab["rows"]]
    rows[3]["role"] = rows[4]["role"] = "scan"
    with pytest.raises(RunFileError, match=r"lines 5-6 .*role 'scan' is not one the reference-psf"):
        _import(lab, rows)


def test_grid_steps_need_their_metadata(lab):
    columns = [c for c in lab["columns"] if not c.startswith("star_")]
    rows = [{k: v for k, v in r.items() if k in columns} for r in lab["rows"]]
    with pytest.raises(RunFileError, match=r"role 'grid' needs the columns star_x_px, star_y_px"):
        _import(lab, rows, columns)


def test_window_past_the_sensor_is_refused(lab):
    rows = [dict(r) for r in lab["rows"]]
    rows[1]["col0"] = rows[2]["col0"] = "250"  # 9 px wide: past the 256 px sensor
    with pytest.raises(RunFileError, match=r"lines 3-4: window 9x9 px at \(250, 124\) extends"):
        _import(lab, rows)


def test_counts_past_the_sensor_bit_depth_are_refused(lab):
    np.save(lab["dir"] / "g0.npy", _frame(value=60000))  # the Cao bench is 12-bit
    with pytest.raises(RunFileError, match=r"counts up to 61000 exceed the 12-bit range"):
        _import(lab)


def test_unknown_procedure_and_bad_params(lab):
    with pytest.raises(ConfigError, match="procedure 'psf': unknown"):
        _import(lab, procedure="psf")
    with pytest.raises(ConfigError, match="frames_per_position"):
        _import(lab, values={"frames_per_position": "0"})
    with pytest.raises(ConfigError, match="unknown centroid algorithm 'cgo'"):
        _import(lab, procedure="scurve", values={"algorithms": "cog,cgo"})
    with pytest.raises(ConfigError, match=r"reference\.run: .* is not a run directory"):
        _import(lab, procedure="scurve", values={"reference.run": str(lab["dir"])})
    assert not lab["out"].exists()


def test_out_may_not_escape_its_parent(lab):
    with pytest.raises(RunFileError, match="no usable characters"):
        import_run(lab["dir"], lab["dir"] / "x.csv", CAO, lab["dir"] / "..", "reference-psf")


def test_cli_reports_a_bad_csv_as_an_error(lab):
    rows = [dict(r) for r in lab["rows"]]
    rows[2]["exposure_ms"] = "fast"
    poses = _write_csv(lab["dir"] / "poses.csv", rows, [*lab["columns"], "exposure_ms"])
    args = ["import", "--frames", str(lab["dir"]), "--poses", str(poses), "--config", str(CAO)]
    args += ["--out", str(lab["out"]), "--procedure", "reference-psf"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1
    assert "line 4: column exposure_ms: 'fast' is not a number" in result.output
    assert not lab["out"].exists()


def test_every_built_in_procedure_declares_its_roles():
    for cls in PROCEDURES.values():
        assert cls.roles, cls.name
        if cls.name == "sky":  # sky frames are made a run by `station sky`, not by an import
            assert set(cls.roles) == {"sky", "dark"}
            continue
        assert {"locate", "dark", "grid"} <= set(cls.roles)
        assert set(cls.roles["grid"]) == {"spot_offset_px", "star_px"}


def test_a_failure_while_writing_ends_the_run_failed(lab, monkeypatch):
    def full_disk(self, record):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Run, "write_step", full_disk)
    with pytest.raises(OSError, match="No space left"):
        _import(lab)
    run = Run.open(lab["out"])
    assert run.status() == "failed"
    assert "No space left" in run.last_stop()["message"]


# ---------------------------------------------------------------- phase-scan columns
VISIT_COLUMNS = ["label", "scan_i", "scan_j", "visit_x_px", "visit_y_px"]


def _phase_lab(lab) -> tuple[list[dict], list[str]]:
    """The lab's recording plus three phase-scan frames: two of one visit, one of another."""
    cells = [("s0.npy", "0", "0", "0", "0"), ("s1.npy", "0", "0", "0", "0")]
    cells.append(("s2.npy", "1", "0", "-1", "0"))
    rows = [dict(r) for r in lab["rows"]]
    for name, i, j, kx, ky in cells:
        np.save(lab["dir"] / name, _frame())
        rows.append(
            {
                "file": name,
                "role": "scan",
                "label": f"scan {i},{j} on {kx},{ky}",
                "col0": "124",
                "row0": "124",
                "spot_offset_x_px": repr(int(kx) - 0.375 + 0.25 * int(i)),
                "spot_offset_y_px": repr(int(ky) - 0.375 + 0.25 * int(j)),
                **dict(zip(VISIT_COLUMNS[1:], (i, j, kx, ky), strict=True)),
            }
        )
    return rows, [*lab["columns"], *VISIT_COLUMNS]


def _cli_import(lab, rows, columns) -> str:
    """`station import --procedure scurve` of `rows`: its output; nothing may be written."""
    poses = _write_csv(lab["dir"] / "poses.csv", rows, columns)
    args = ["import", "--frames", str(lab["dir"]), "--poses", str(poses), "--config", str(CAO)]
    args += ["--out", str(lab["out"]), "--procedure", "scurve", "--no-report"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1, result.output
    assert not lab["out"].exists()
    return result.output.replace(str(poses), "poses.csv")


def test_phase_scan_columns_give_the_steps_node_and_visit(lab):
    rows, columns = _phase_lab(lab)
    poses = _write_csv(lab["dir"] / "poses.csv", rows, columns)
    scan = [g for g in group_steps(read_poses(poses, lab["dir"]), poses) if g.role == "scan"]
    assert [(g.label, len(g.rows), g.meta["scan"], g.meta["visit"]) for g in scan] == [
        ("scan 0,0 on 0,0", 2, [0, 0], [0, 0]),
        ("scan 1,0 on -1,0", 1, [1, 0], [-1, 0]),
    ]
    assert scan[1].meta["spot_offset_px"] == [-1.125, -0.375]


def _bad_rows(*problems: str) -> str:
    """The importer's message for bad rows of poses.csv, one problem a row."""
    listed = "".join(f"  - {p}\n" for p in problems)
    return (
        f"error: poses file poses.csv: {len(problems)} bad row(s):\n{listed}"
        "Fix these cells (see docs/import.md) and import again.\n"
    )


def test_a_visit_column_missing_is_named_with_its_line(lab):
    rows, columns = _phase_lab(lab)
    rows[6]["visit_y_px"] = ""
    assert _cli_import(lab, rows, columns) == _bad_rows(
        "line 8: columns visit_x_px, visit_y_px: give both or neither"
    )
    rows, columns = _phase_lab(lab)
    for row in rows[5:]:
        row["scan_i"] = row["scan_j"] = ""
    output = _cli_import(lab, rows, columns)
    assert "3 bad row(s)" in output
    for line in (7, 8, 9):
        assert (
            f"  - line {line}: columns visit_x_px, visit_y_px: a phase-scan visit needs its "
            "node in scan_i, scan_j too (give all four or none)\n"
        ) in output


def test_a_visit_that_is_not_an_integer_is_refused(lab):
    rows, columns = _phase_lab(lab)
    rows[5]["visit_x_px"], rows[7]["scan_j"] = "0.5", "one"
    assert _cli_import(lab, rows, columns) == _bad_rows(
        "line 7: column visit_x_px: '0.5' is not an integer",
        "line 9: column scan_j: 'one' is not an integer",
    )


def test_the_frames_of_one_visit_agree_on_it(lab):
    rows, columns = _phase_lab(lab)
    rows[6]["visit_x_px"] = "1"
    assert _cli_import(lab, rows, columns) == (
        "error: poses file poses.csv line 8: step metadata (columns visit_x_px, visit_y_px) "
        "{'visit': [1, 0]} differs from {'visit': [0, 0]} of the step 'scan 0,0 on 0,0' started "
        "at line 7; the frames of one step share pose, role, metadata, window, exposure and lamp "
        "intensity (give them another label)\n"
    )


def test_a_scan_is_all_phase_visits_or_none(lab):
    rows, columns = _phase_lab(lab)
    rows[7]["visit_x_px"] = rows[7]["visit_y_px"] = ""
    assert _cli_import(lab, rows, columns) == (
        "error: poses file poses.csv line 9 (step 'scan 1,0 on -1,0'): a scan step without "
        "visit_x_px, visit_y_px, but the step 'scan 0,0 on 0,0' (lines 7-8) has them; a phase "
        "scan gives scan_i, scan_j, visit_x_px, visit_y_px on every scan row, a grid scan gives "
        "no visit\n"
    )
