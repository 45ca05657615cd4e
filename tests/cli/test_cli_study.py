"""`station study` and `station compare` as an operator types them: clear errors, no traceback."""

from __future__ import annotations

import socket

from .conftest import HE, station


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_study_with_an_unreachable_scheduler_names_it(tmp_path):
    address = f"tcp://127.0.0.1:{_free_port()}"
    result = station(
        "study",
        "distortion",
        "--config",
        HE,
        "--trials",
        "2",
        "--out",
        tmp_path,
        "--name",
        "s",
        "--scheduler",
        address,
    )
    assert result.exit_code == 1
    assert f"cannot reach the Dask scheduler at {address}" in result.output
    assert (tmp_path / "s" / "study.json").exists()  # the study can be resumed later


def test_study_needs_its_arguments_and_a_study_to_resume(tmp_path):
    result = station("study", "distortion", "--out", tmp_path)
    assert result.exit_code == 2
    assert "--config" in result.output and "--trials" in result.output
    result = station("study", "--resume", tmp_path)
    assert result.exit_code == 1 and "is not a study" in result.output
    result = station("study", "reference-psf", "--config", HE, "--trials", "2", "--out", tmp_path)
    assert result.exit_code == 1 and "no scored quantities" in result.output
    result = station("study", "scurve", "--config", HE, "--trials", "2", "--out", tmp_path)
    assert result.exit_code == 1 and "does not run on a 'sensor'-mount bench" in result.output
    assert not any(tmp_path.iterdir())  # refused before anything is written


def test_compare_of_files_that_are_not_calibrations(tmp_path):
    (tmp_path / "a.json").write_text("{}")
    result = station("compare", tmp_path / "a.json", tmp_path / "a.json")
    assert result.exit_code == 1 and "not a calibration.json" in result.output
