"""The schema version of the results sections (`procedures/results_schema.py`; docs/run-format.md,
"Schema versions of the results sections"), on sections of real simulated runs (the shared
`sim_run` presets): each holds ``schema_version``, reads to a dataclass that writes it back key
for key and reads back equal; the same section without the key (a run analysed before it was
written) reads as version 1; a newer version is refused, also by `station report`, with a message
that says a newer station wrote it and to upgrade. The sky section's round trip:
tests/sky/test_places_results.py."""

from __future__ import annotations

import shutil

import pytest
from click.testing import CliRunner

from procedures.distortion.results import SCHEMA_VERSION as DISTORTION_SCHEMA
from procedures.distortion.results import DistortionResults
from procedures.reference_psf.results import SCHEMA_VERSION as REFERENCE_SCHEMA
from procedures.reference_psf.results import ReferencePsfResults
from procedures.results_schema import SCHEMA_KEY, schema_version
from procedures.scurve.results import SCHEMA_VERSION as SCURVE_SCHEMA
from procedures.scurve.results import ScurveResults
from station.app.cli import main
from station.errors import ResultsSchemaTooNew, RunFileError
from station.runfile import Run

# section -> (its results class and schema version, the run: config, preset, overrides)
SECTIONS = {
    "reference-psf": (ReferencePsfResults, REFERENCE_SCHEMA, "sim-cao2019", "small"),
    "scurve": (ScurveResults, SCURVE_SCHEMA, "sim-cao2019", "phase-tiny"),
    "distortion": (DistortionResults, DISTORTION_SCHEMA, "sim-he2011", "grid5-brown"),
}


@pytest.fixture(scope="module", params=list(SECTIONS))
def stored(request, sim_run):
    """(section name, results class, its schema version, the run, the stored section)."""
    name = request.param
    cls, version, config, preset = SECTIONS[name]
    run_dir = sim_run(config, name, preset)
    section = Run.open(run_dir).read_results()[name]
    assert "error" not in section, section
    return name, cls, version, run_dir, section


def test_a_section_holds_its_schema_version_and_round_trips(stored):
    _, cls, version, _, section = stored
    assert section[SCHEMA_KEY] == version == 1
    results = cls.from_json(section)
    assert results.to_json() == section
    assert cls.from_json(results.to_json()) == results


def test_a_section_written_before_the_key_reads_as_version_1(stored):
    name, cls, version, _, section = stored
    old = {k: v for k, v in section.items() if k != SCHEMA_KEY}
    assert schema_version(name, old, version) == 1
    assert cls.from_json(old) == cls.from_json(section)
    assert cls.from_json(old).to_json() == section  # a re-analysis writes the key


def test_a_newer_or_a_malformed_version_is_refused(stored):
    name, cls, version, _, section = stored
    with pytest.raises(ResultsSchemaTooNew, match="newer station.*upgrade") as refused:
        cls.from_json({**section, SCHEMA_KEY: version + 1})
    assert (refused.value.section, refused.value.version) == (name, version + 1)
    for bad in (0, -1, "1", 1.0, True, None):
        with pytest.raises(RunFileError, match="not a schema version"):
            cls.from_json({**section, SCHEMA_KEY: bad})


def test_report_of_a_run_from_a_newer_station_says_to_upgrade(stored, tmp_path):
    name, _, version, run_dir, section = stored
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    Run.open(copy).write_results(name, {**section, SCHEMA_KEY: version + 1})
    result = CliRunner().invoke(main, ["report", str(copy)])
    assert result.exit_code == 1, result.output
    assert f"results section {name!r} has schema_version {version + 1}" in result.stderr
    assert "newer station" in result.stderr and "upgrade" in result.stderr
    assert "Traceback" not in result.output
