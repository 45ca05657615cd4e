"""Finished reduced runs, one per procedure kind, built once per session, and their exports.

The fault-injection tests copy them (`shutil.copytree`) and damage the copy, never the original.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from station.app import study as studies
from station.app.runner import run_single, write_report_recorded
from station.config import load_config
from station.files import atomic_write_text, dumps
from station.run_fits import export_fits_run
from station.run_hdf5 import export_hdf5

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
CAO = CONFIGS / "sim-cao2019.toml"
HE = CONFIGS / "sim-he2011.toml"

# reduced parameters (as in tests/importer/conftest.py, tests/study/test_study.py and
# tests/cli/test_cli_full.py, smaller): 18 reference steps, a 0.5 px S-curve grid, 5 x 5 field
# points
REFERENCE = {"frames_per_position": 3, "dark_frames": 3, "window_px": 5}
SCURVE = {"step_px": 0.5, "scan": "grid", "algorithms": "cog", "frames_per_position": 2}
DISTORTION = {
    "grid_n": "5",
    "model": "brown",
    "frames_per_point": "2",
    "roll_steps": "0",
    "reference.frames_per_position": "2",
    "dark_frames": "2",
}


@pytest.fixture(scope="session")
def runs(tmp_path_factory) -> dict[str, Path]:
    """{"reference-psf", "scurve", "distortion"}: finished runs with results (the reference
    run also with its report), each written by `station.app.runner` as `station run` does
    (about 30 s together)."""
    out = tmp_path_factory.mktemp("integrity-runs")
    quiet = {"progress_mode": "quiet", "report": False}
    reference = run_single("reference-psf", load_config(CAO), out, REFERENCE, name="ref", **quiet)
    write_report_recorded(reference, renders=False)  # the 3-D render probe alone takes ~15 s
    values = {**SCURVE, "reference.run": str(reference)}
    scurve = run_single("scurve", load_config(CAO), out, values, name="sc", **quiet)
    distortion = run_single("distortion", load_config(HE), out, DISTORTION, name="dist", **quiet)
    return {"reference-psf": reference, "scurve": scurve, "distortion": distortion}


@pytest.fixture(scope="session")
def exports(runs, tmp_path_factory) -> dict[str, Path]:
    """{"hdf5", "fits"}: the reference run exported (each with its FILE.sha256 sidecar)."""
    out = tmp_path_factory.mktemp("integrity-exports")
    return {
        "hdf5": export_hdf5(runs["reference-psf"], out / "ref.h5"),
        "fits": export_fits_run(runs["reference-psf"], out / "ref.fits"),
    }


@pytest.fixture(scope="session")
def study_dir(tmp_path_factory) -> Path:
    """A study of two trials whose records are written (both failed: the summary needs no
    quantities), as `station study` leaves it; `station study --resume` reads it."""
    folder = tmp_path_factory.mktemp("integrity-study") / "st"
    header = studies.create_study(folder, "distortion", load_config(HE), 2, {}, None)
    for k in range(header["trials"]):
        record = {"trial": k, "status": "failed", "seconds": 0.1, "error": {"type": "X"}}
        atomic_write_text(studies.trial_path(folder, k), dumps(record, indent=1))
    return folder


def copy_run(source: Path, target_parent: Path) -> Path:
    """A copy of run folder `source` under `target_parent` (same folder name)."""
    target = target_parent / source.name
    shutil.copytree(source, target)
    return target
