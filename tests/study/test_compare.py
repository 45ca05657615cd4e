"""`station compare`: typed errors for files that are not calibrations."""

from __future__ import annotations

import pytest

from procedures.distortion import Distortion
from station.compare import compare_calibrations
from station.errors import RunFileError

READ = Distortion.calibration_figures  # the reader of calibration.json


def test_not_a_calibration_is_a_clear_error(tmp_path):
    (tmp_path / "x.json").write_text('{"a": 1}')
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(RunFileError, match="not a calibration.json"):
        compare_calibrations(tmp_path / "x.json", tmp_path / "x.json", READ)
    with pytest.raises(RunFileError, match="bad.json: not a readable calibration"):
        compare_calibrations(tmp_path / "bad.json", tmp_path / "x.json", READ)
    with pytest.raises(RunFileError, match="give a calibration.json or a distortion run"):
        compare_calibrations(tmp_path, tmp_path / "x.json", READ)
