"""`station export --format fits-run`: one FITS file, a primary HDU with the run header, one
frame-cube HDU per step with pose, exposure and window cards and the event table; read back by
`read_fits_run`, restored by `station import --fits-run`, and a FITS file without those cards is
refused by name. `--format frames` is the import format."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits
from click.testing import CliRunner

from station.app.cli import main
from station.devices import Roi
from station.errors import RunFileError
from station.run_fits import export_fits_run, read_fits_run, restore_fits_run
from station.runfile import Run, StepRecord

COLLIMATOR = {
    "ready": True,
    "warming_up": False,
    "lamp_fault": False,
    "over_temperature": False,
    "shutter_open": True,
    "intensity": 0.5,
    "temperature_c": 24.25,
    "lamp_hours": 12.5,
}


def _make_run(path: Path, n_steps: int = 4) -> Run:
    """A small synthetic run: a dark without commanded pose, then grid steps (operator 'Zoë')."""
    run = Run.create(path, {"run_id": "fits-test", "operator": "Zoë", "procedure": {"name": "x"}})
    rng = np.random.default_rng(7)
    with run.open_event_log() as log:
        log.append("start", pid=0, host="test")
        for index in range(1, n_steps + 1):
            dark = index == 1
            pose = {"X": 0.01 * index, "Y": -0.002, "Z": 0.0, "U": 0.0, "V": 0.125, "W": 0.0}
            record = StepRecord(
                index=index,
                label="dark" if dark else f"grid µ{index}",
                meta={"role": "dark"} if dark else {"role": "grid", "spot_offset_px": [0.25, -0.5]},
                pose_commanded=None if dark else pose,
                pose_readback=pose,
                frames=rng.integers(0, 65536, size=(3, 7, 9), dtype=np.uint16),
                timestamps_s=np.array([0.5, 0.75, math.nan]) + index,
                roi=Roi(100 + index, 50, 9, 7),
                collimator={**COLLIMATOR, "shutter_open": not dark},
                exposure_ms=12.5,
                t_start_s=float(index),
                t_end_s=index + 0.9,
                camera_meta={"temperature_c": 31.5},
            ).normalised()
            run.write_step(record)
        log.append("stop", status="success", message="", device=None)
    return run


@pytest.fixture
def exported(tmp_path) -> tuple[Run, Path]:
    run = _make_run(tmp_path / "run")
    out = tmp_path / "run.fits"
    result = CliRunner().invoke(main, ["export", str(run.path), "--format", "fits-run"])
    assert result.exit_code == 0, result.output
    return run, out


def test_one_hdu_per_step_with_pose_and_exposure_cards(exported):
    run, out = exported
    with fits.open(out) as hdus:
        assert len(hdus) == 1 + run.n_steps + 1
        assert hdus[-1].name == "EVENTS"
        assert [json.loads(row) for row in hdus[-1].data["EVENT"]] == run.events()
        primary = hdus[0].header
        assert (primary["RUNID"], primary["NSTEPS"], primary["RUNSTAT"]) == (
            "fits-test",
            4,
            "success",
        )
        assert primary["OBSERVER"] == "Zo\\xeb"  # FITS cards are ASCII
        for record, hdu in zip(run.steps(), hdus[1:-1], strict=True):
            card = hdu.header
            assert hdu.name == f"STEP{record.index:06d}"
            assert hdu.data.dtype == np.uint16 and hdu.data.shape == (3, 7, 9)
            # bit-exact: export round trip of integer frames and stored arrays: exact
            np.testing.assert_array_equal(hdu.data, record.frames)
            assert card["EXPTIME"] == pytest.approx(0.0125, rel=1e-15)
            assert "[s]" in card.comments["EXPTIME"] and card["BUNIT"] == "adu"
            assert [card[f"POS_{a}"] for a in "XYZUVW"] == list(record.pose_readback.values())
            assert "[mm]" in card.comments["POS_X"] and "[deg]" in card.comments["POS_V"]
            assert ("CMD_X" in card) == (record.pose_commanded is not None)
            assert (card["ROICOL0"], card["ROIROW0"]) == (record.roi.col0, record.roi.row0)
            assert card["HIERARCH COLLIMATOR SHUTTER_OPEN"] == record.collimator["shutter_open"]
            assert card["HIERARCH COLLIMATOR TEMPERATURE_C"] == 24.25
            assert card["ROLE"] == record.meta["role"]


def test_read_back_gives_the_step_records(exported):
    run, out = exported
    header, config_text, steps = read_fits_run(out)
    assert header == run.header and config_text == run.config_text()
    for a, b in zip(run.steps(), steps, strict=True):
        assert a.info() == b.info()
        # bit-exact: export round trip of integer frames and stored arrays: exact
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.timestamps_s, b.timestamps_s)  # NaN included


def test_fits_without_the_cards_is_refused_by_name(exported, tmp_path):
    plain = tmp_path / "frame.fits"
    fits.PrimaryHDU(np.zeros((4, 4), dtype=np.uint16)).writeto(plain)
    with pytest.raises(RunFileError, match=r"frame\.fits is a FITS file but not a one-file FITS"):
        read_fits_run(plain)
    _, out = exported
    with fits.open(out, mode="update") as hdus:
        del hdus[3].header["EXPTIME"]
        del hdus[3].header["STEPJSON"]
    _, _, steps = read_fits_run(out)
    with pytest.raises(RunFileError, match=r"run\.fits: HDU 3 \(STEP000003\) lacks the cards "):
        list(steps)
    text = tmp_path / "text.fits"
    text.write_text("SIMPLE? no")
    with pytest.raises(RunFileError, match=r"text\.fits is not a readable FITS file"):
        read_fits_run(text)


def test_truncated_fits_run_is_refused_by_name(exported, tmp_path):
    _, out = exported
    with fits.open(out) as hdus:
        last_frames_at = hdus.fileinfo(len(hdus) - 2)["datLoc"]
        events_at = hdus.fileinfo(len(hdus) - 1)["datLoc"]
    cut = tmp_path / "cut.fits"
    data = out.read_bytes()
    cut.write_bytes(data[: last_frames_at + 100])  # into the last step's frames
    _, _, steps = read_fits_run(cut)
    with pytest.raises(RunFileError, match=r"cut\.fits: .*(ends inside the frames|ends \(or is)"):
        list(steps)
    cut.write_bytes(data[: events_at + 10])  # into the event table
    with pytest.raises(RunFileError, match=r"cut\.fits: HDU 5 \(EVENTS\): the file ends inside"):
        restore_fits_run(cut, tmp_path / "restored")
    assert not (tmp_path / "restored").exists() and not list(tmp_path.glob(".restored*"))


def test_import_restores_the_run_and_recomputes_its_results(reference_run, tmp_path):
    exported = tmp_path / "ref.fits"
    export_fits_run(reference_run, exported)
    out = tmp_path / "restored"
    result = CliRunner().invoke(main, ["import", "--fits-run", str(exported), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "restored 18 steps" in result.output and "recomputed" in result.output
    a, b = Run.open(reference_run), Run.open(out)
    assert {k: v for k, v in b.header.items() if k != "imported_from"} == a.header
    assert b.header["imported_from"]["fits_run"] == str(exported.resolve())
    assert b.config_text() == a.config_text()
    assert b.events()[: len(a.events())] == a.events()
    assert [e["event"] for e in b.events()[len(a.events()) :]] == ["imported", "analysis"]
    assert b.status() == a.status() == "success"
    for step_a, step_b in zip(a.steps(), b.steps(), strict=True):
        # bit-exact: export round trip of integer frames and stored arrays: exact
        np.testing.assert_array_equal(step_a.frames, step_b.frames)
        assert step_a.info() == step_b.info()
    # the file holds no results: the raw data alone give the same ones again
    assert b.read_results() == a.read_results()
    assert (out / "report" / "index.html").is_file()


def test_import_of_a_format_1_file_or_into_a_used_folder_is_refused(exported, tmp_path):
    _, out = exported
    used = tmp_path / "used"
    used.mkdir()
    (used / "x").write_text("")
    result = CliRunner().invoke(main, ["import", "--fits-run", str(out), "--out", str(used)])
    assert result.exit_code != 0 and "is not an empty folder" in result.output
    with fits.open(out, mode="update") as hdus:
        hdus[0].header["RUNFMTV"] = 1
    with pytest.raises(RunFileError, match=r"format 1, which holds no event log"):
        restore_fits_run(out, tmp_path / "restored")
    assert not (tmp_path / "restored").exists()


def test_existing_output_is_refused(exported):
    run, out = exported
    with pytest.raises(RunFileError, match=r"run\.fits exists; give another --out"):
        export_fits_run(run.path, out)


def test_frames_format_writes_the_import_input(tmp_path):
    run = _make_run(tmp_path / "run", n_steps=2)
    result = CliRunner().invoke(
        main, ["export", str(run.path), "--format", "frames", "--frame-format", "fits"]
    )
    assert result.exit_code == 0, result.output
    folder = tmp_path / "run-frames"
    assert (folder / "poses.csv").is_file() and len(list(folder.glob("*.fits"))) == 6
