"""Bad input to `station sky`: refused with a typed error naming the file, before any run
directory is made, and nothing in the frames folder is written."""

from __future__ import annotations

import numpy as np
import pytest

from station.app.sky_check import run_sky
from station.errors import RunFileError

TIME = "2026-03-01T00:00:00.000Z"


def _folder(tmp_path, frames: dict[str, bytes | np.ndarray]):
    folder = tmp_path / "frames"
    (folder / "sky").mkdir(parents=True)
    rows = ["file,role,time_utc,exposure_ms"]
    for name, data in frames.items():
        if isinstance(data, np.ndarray):
            np.save(folder / name, data)
        else:
            (folder / name).write_bytes(data)
        rows.append(f"{name},sky,{TIME},100")
    (folder / "frames.csv").write_text("\n".join(rows) + "\n")
    return folder


def _listing(folder):
    return sorted((p.name, p.stat().st_mtime_ns) for p in folder.rglob("*"))


def test_calibration_run_without_calibration_json_is_refused(tmp_path):
    folder = _folder(tmp_path, {"sky/a.npy": np.zeros((8, 8), np.uint16)})
    empty = tmp_path / "not-a-calibration"
    empty.mkdir()
    with pytest.raises(RunFileError, match="calibration.json"):
        run_sky(folder, empty, tmp_path / "out", report=False)
    assert not (tmp_path / "out").exists()


def test_frame_of_another_size_is_refused_naming_it(tmp_path, sky_calibration):
    folder = _folder(tmp_path, {"sky/small.npy": np.zeros((100, 120), np.uint16)})
    before = _listing(folder)
    with pytest.raises(RunFileError, match=r"small\.npy.*120 x 100"):
        run_sky(folder, sky_calibration, tmp_path / "out", report=False)
    assert not (tmp_path / "out").exists()
    assert _listing(folder) == before


def test_unreadable_frame_is_refused_naming_it(tmp_path, sky_calibration):
    folder = _folder(tmp_path, {"sky/broken.npy": b"\x93NUMPY garbage"})
    with pytest.raises(RunFileError, match=r"broken\.npy"):
        run_sky(folder, sky_calibration, tmp_path / "out", report=False)
    assert not (tmp_path / "out").exists()


def test_bad_frames_csv_rows_are_refused(tmp_path, sky_calibration):
    folder = _folder(tmp_path, {"sky/a.npy": np.zeros((8, 8), np.uint16)})
    (folder / "frames.csv").write_text(
        "file,role,time_utc,exposure_ms\nsky/a.npy,sky,yesterday,1\n"
    )
    with pytest.raises(RunFileError, match="line 2: time_utc"):
        run_sky(folder, sky_calibration, tmp_path / "out", report=False)
