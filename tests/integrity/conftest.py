"""Finished reduced runs, one per procedure kind, built once per session, and their exports.

The fault-injection tests copy them (`shutil.copytree`) and damage the copy, never the original.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from station.app import study as studies
from station.app.runner import write_report_recorded
from station.config import load_config
from station.configs import shipped_config
from station.files import atomic_write_text, dumps
from station.run_fits import export_fits_run
from station.run_hdf5 import export_hdf5


@pytest.fixture(scope="session")
def runs(sim_run, tmp_path_factory) -> dict[str, Path]:
    """{"reference-psf", "scurve", "distortion"}: finished runs with results on the reduced
    presets, each written by `station.app.runner` as `station run` does (about 30 s together);
    the reference run is a copy of the shared one, with its report (recorded in its index)."""
    shared = sim_run("sim-cao2019", "reference-psf", "small")
    reference = copy_run(shared, tmp_path_factory.mktemp("integrity-runs"))
    write_report_recorded(reference, renders=False)  # the 3-D render probe alone takes ~15 s
    return {
        "reference-psf": reference,
        "scurve": sim_run("sim-cao2019", "scurve", "grid-cog", **{"reference.run": shared}),
        "distortion": sim_run("sim-he2011", "distortion", "grid5-brown"),
    }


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
    he = load_config(shipped_config("sim-he2011"))
    header = studies.create_study(folder, "distortion", he, 2, {}, None)
    for k in range(header["trials"]):
        record = {"trial": k, "status": "failed", "seconds": 0.1, "error": {"type": "X"}}
        atomic_write_text(studies.trial_path(folder, k), dumps(record, indent=1))
    return folder


def copy_run(source: Path, target_parent: Path) -> Path:
    """A copy of run folder `source` under `target_parent` (same folder name)."""
    target = target_parent / source.name
    shutil.copytree(source, target)
    return target
