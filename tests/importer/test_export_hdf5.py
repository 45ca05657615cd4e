"""`station export --format hdf5` and `station import --hdf5`: a simulated run travels through one
HDF5 file and comes back identical (raw data, results, logs; re-analysis gives the same results);
damaged or foreign files give a typed error naming the file, and leave nothing behind."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from station.app.cli import main
from station.app.runner import reanalyze
from station.devices import STAGE_AXES
from station.errors import RunFileError
from station.run_hdf5 import HDF5_FORMAT, export_hdf5, restore_hdf5
from station.runfile import Run


@pytest.fixture(scope="module")
def original(reference_run) -> Path:
    """The shared reduced reference-psf run (conftest)."""
    return reference_run


@pytest.fixture(scope="module")
def exported(original, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("exported") / "ref.h5"
    result = CliRunner().invoke(main, ["export", str(original), "--format", "hdf5", "--out", out])
    assert result.exit_code == 0, result.output
    assert out.is_file() and not list(out.parent.glob(".*tmp*"))
    return out


def test_round_trip_through_one_file_gives_identical_run_and_results(original, exported, tmp_path):
    out = tmp_path / "restored"
    result = CliRunner().invoke(main, ["import", "--hdf5", str(exported), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "restored 18 steps" in result.output
    a, b = Run.open(original), Run.open(out)
    assert (b.path / "results.json").read_text() == (a.path / "results.json").read_text()
    assert b.config_text() == a.config_text()
    assert {k: v for k, v in b.header.items() if k != "imported_from"} == a.header
    assert b.header["imported_from"]["hdf5"] == str(exported.resolve())
    assert b.events()[: len(a.events())] == a.events()
    assert [e["event"] for e in b.events()[len(a.events()) :]] == ["imported"]
    assert b.status() == a.status() == "success"
    logs = sorted(p.name for p in a.devices_dir.iterdir())
    assert logs and logs == sorted(p.name for p in b.devices_dir.iterdir())
    for name in logs:
        assert (b.devices_dir / name).read_bytes() == (a.devices_dir / name).read_bytes()
    for name in [p.stem for p in a.results_dir.glob("*.npz")]:
        arrays_a, arrays_b = a.load_array(name), b.load_array(name)
        assert sorted(arrays_a) == sorted(arrays_b)
        for key in arrays_a:
            # bit-exact: the re-analysis of identical frames on one machine: exact by design
            np.testing.assert_array_equal(arrays_a[key], arrays_b[key])
    assert a.n_steps == b.n_steps == 18
    for step_a, step_b in zip(a.steps(), b.steps(), strict=True):
        assert step_b.frames.dtype == np.uint16
        # bit-exact: export round trip of integer frames and stored arrays: exact
        np.testing.assert_array_equal(step_a.frames, step_b.frames)
        np.testing.assert_array_equal(step_a.timestamps_s, step_b.timestamps_s)
        assert step_a.info() == step_b.info()
    assert (out / "report" / "index.html").is_file()

    # the raw data alone give the same results again
    (out / "results.json").unlink()
    reanalyze(out, report=False)
    assert (b.path / "results.json").read_text() == (a.path / "results.json").read_text()


def test_layout_carries_units_and_the_step_data(original, exported):
    run = Run.open(original)
    with h5py.File(exported, "r") as f:
        assert f.attrs["format"] == HDF5_FORMAT and f.attrs["n_steps"] == 18
        assert f.attrs["n_frames"] == sum(r.n_frames for r in run.steps())
        assert json.loads(f["run.json"].asstr()[()]) == run.header
        assert f["config.toml"].asstr()[()] == run.config_text()
        assert sorted(f["steps"]) == [f"{k:06d}" for k in range(1, 19)]
        for record in run.steps():
            group = f["steps"][f"{record.index:06d}"]
            assert group["frames"].dtype == np.uint16 and group["frames"].attrs["unit"] == "adu"
            # bit-exact: export round trip of integer frames and stored arrays: exact
            np.testing.assert_array_equal(group["frames"][()], record.frames)
            assert group["timestamps_s"].attrs["unit"] == "s"
            readback = group["pose_readback"]
            assert list(readback.attrs["axes"]) == list(STAGE_AXES)
            assert list(readback.attrs["unit"]) == ["mm", "mm", "mm", "deg", "deg", "deg"]
            assert list(readback[()]) == [record.pose_readback[a] for a in STAGE_AXES]
            assert group.attrs["exposure_ms"] == record.exposure_ms
            assert group.attrs["label"] == record.label
            roi = record.roi
            assert list(group.attrs["roi_px"]) == [roi.col0, roi.row0, roi.width, roi.height]
            assert dict(group["collimator"].attrs) == record.collimator
        assert sorted(f["devices"]) == sorted(p.name for p in run.devices_dir.iterdir())
        assert "reference_epsf" in f["results"]


# ---------------------------------------------------------------- bad input
def test_truncated_file_names_the_file_and_leaves_nothing(exported, tmp_path):
    cut = tmp_path / "cut.h5"
    data = exported.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "restored"
    with pytest.raises(RunFileError, match=r"cut\.h5 is an unreadable HDF5 file .*truncated"):
        restore_hdf5(cut, out)
    assert not out.exists() and not list(tmp_path.glob(".*tmp*"))
    result = CliRunner().invoke(main, ["import", "--hdf5", str(cut), "--out", str(out)])
    assert result.exit_code == 1
    assert "cut.h5" in result.output and "truncated or damaged" in result.output


def test_hdf5_that_is_not_a_run_export(tmp_path):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["image"] = np.zeros((4, 4))
    with pytest.raises(RunFileError, match=r"other\.h5 is an HDF5 file but not a run export"):
        restore_hdf5(other, tmp_path / "restored")
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    with pytest.raises(RunFileError, match=r"notes\.h5 is not an HDF5 file"):
        restore_hdf5(text, tmp_path / "restored")
    assert not (tmp_path / "restored").exists()


def test_export_missing_a_step_is_refused(exported, tmp_path):
    damaged = tmp_path / "damaged.h5"
    damaged.write_bytes(exported.read_bytes())
    with h5py.File(damaged, "a") as f:
        del f["steps/000007"]
    out = tmp_path / "restored"
    with pytest.raises(RunFileError, match=r"damaged\.h5: the file says 18 steps .*incomplete"):
        restore_hdf5(damaged, out)
    assert not out.exists() and not list(tmp_path.glob(".*tmp*"))


def test_export_refuses_an_existing_file_and_a_non_run(original, exported, tmp_path):
    with pytest.raises(RunFileError, match="exists; give another --out"):
        export_hdf5(original, exported)
    with pytest.raises(RunFileError, match="is not a run directory"):
        export_hdf5(tmp_path, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()


def test_import_refuses_a_non_empty_target_and_frame_options(exported, tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(RunFileError, match="is not an empty folder"):
        restore_hdf5(exported, tmp_path / "full")
    args = ["import", "--hdf5", str(exported), "--out", str(tmp_path / "r")]
    result = CliRunner().invoke(main, [*args, "--procedure", "scurve"])
    assert result.exit_code == 2 and "--procedure: not used with --hdf5" in result.output
    result = CliRunner().invoke(main, ["import", "--out", str(tmp_path / "r")])
    assert (
        result.exit_code == 2
        and "--frames: required (or give --hdf5 FILE or --fits-run" in result.output
    )
    assert not (tmp_path / "r").exists()
