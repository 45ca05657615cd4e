"""Fault injection over every kind of run file and both exports.

Each case damages ONE file of a copy of a finished run (truncated at several lengths, one byte
flipped, deleted, emptied, or - for JSON files - still valid JSON with wrong types), runs one
reader of that file through the CLI and asserts:

1. the reader fails with a typed error: exit status non-zero, no traceback on the terminal,
   the message names the damaged file;
2. `station verify` flags the file (exit status 1, the file named in a problem line);
3. no previously valid result or raw file changed: every file of the run folder hashes as
   before, except the append-only logs (events.jsonl, checksums.jsonl), which may only have
   grown, and the new failure records (results/failed-<utc>.json);
4. the reader's traceback went to the run's events.jsonl (when that log is not the damaged file).

Readers are tested on the files they read (e.g. `compare` reads calibration.json, not steps).
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from station.app.cli import main

from .conftest import copy_run

# "truncate-tail" cuts 7 bytes: cutting only the final newline of a log is what a crash does,
# and the log's own repair (a newline before the next line) heals it
TRUNCATIONS = ("truncate-half", "truncate-tail", "truncate-to-1")
BINARY_FAULTS = (*TRUNCATIONS, "flip-byte", "delete", "zero-length")
JSON_FAULTS = (*BINARY_FAULTS, "wrong-types")
RUN_READERS = ("analyze", "report", "export-hdf5", "export-fits")

# (run kind, file, readers of that file); every file is also checked by `station verify`
TARGETS: list[tuple[str, str, tuple[str, ...]]] = [
    ("reference-psf", "run.json", RUN_READERS),
    ("reference-psf", "events.jsonl", RUN_READERS),
    ("reference-psf", "config.toml", RUN_READERS),
    ("reference-psf", "steps/000003.npz", ("analyze", "export-hdf5", "export-fits")),
    ("reference-psf", "results.json", ("analyze", "report", "export-hdf5")),
    ("reference-psf", "results/reference_epsf.npz", ("report", "export-hdf5")),
    ("reference-psf", "devices/stage.log", ("export-hdf5",)),
    ("reference-psf", "devices/collimator.log", ("export-hdf5",)),
    ("scurve", "steps/000002.npz", ("analyze",)),
    ("scurve", "results.json", ("report",)),
    ("distortion", "calibration.json", ("compare", "export-hdf5")),
    ("export", "hdf5", ("import-hdf5",)),
    ("export", "fits", ("import-fits",)),
    ("study", "study.json", ("study-resume",)),
    ("study", "trials/000001.json", ("study-resume",)),
]


def _faults(rel: str) -> tuple[str, ...]:
    return JSON_FAULTS if rel.endswith((".json", ".jsonl")) else BINARY_FAULTS


# `station analyze` recomputes a results.json that is gone (nothing is lost: the raw data
# give it back); that is the recovery, not an error
NOT_AN_ERROR = {("results.json", "delete", "analyze")}

CASES = [
    pytest.param(kind, rel, fault, reader, id=f"{kind}:{rel}:{fault}:{reader}")
    for kind, rel, readers in TARGETS
    for fault in _faults(rel)
    for reader in readers
    if (rel, fault, reader) not in NOT_AN_ERROR
]


def test_the_case_count_is_what_the_report_states():
    """The number of fault-injection cases (docs/run-format.md and the report quote it)."""
    assert len(CASES) == 195


# --------------------------------------------------------------------------- faults
def _wrong_types(rel: str, data: bytes) -> bytes:
    """Still valid JSON (or JSON lines), with a value of the wrong type."""
    if rel.endswith(".jsonl"):
        lines = data.decode().splitlines()
        first = json.loads(lines[0])
        lines[0] = json.dumps(list(first.values()))  # an array where an event object is
        return ("\n".join(lines) + "\n").encode()
    obj = json.loads(data)
    if rel.endswith("run.json"):
        obj["params"] = list(obj["params"])  # names where {name: {value, unit}} is
    elif rel.endswith("calibration.json"):
        obj["focal_mm"] = str(obj["focal_mm"])  # text where a number is
    else:  # results.json
        obj = {name: [section] for name, section in obj.items()}  # arrays where objects are
    return json.dumps(obj, indent=2).encode()


def inject(path: Path, rel: str, fault: str) -> None:
    """Damage the file `path` (whose run-relative name is `rel`) with `fault`."""
    data = path.read_bytes()
    assert len(data) > 16, f"{path} is too small to damage meaningfully"
    if fault == "delete":
        path.unlink()
        return
    damaged = {
        "truncate-half": lambda: data[: len(data) // 2],
        "truncate-tail": lambda: data[:-7],
        "truncate-to-1": lambda: data[:1],
        "zero-length": lambda: b"",
        "flip-byte": lambda: (
            data[: len(data) // 2]
            + bytes([data[len(data) // 2] ^ 0x01])
            + data[len(data) // 2 + 1 :]
        ),
        "wrong-types": lambda: _wrong_types(rel, data),
    }[fault]()
    assert damaged != data
    path.write_bytes(damaged)


# --------------------------------------------------------------------------- snapshots
GROWING = ("events.jsonl", "checksums.jsonl")
NEW_ALLOWED = re.compile(r"^results/failed-\d{8}T\d{6}\d*Z\.json$")


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file below `folder` (the lock excepted): the append-only logs by content, the
    others by SHA-256."""
    found = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and p.name != ".lock"):
        rel = path.relative_to(folder).as_posix()
        data = path.read_bytes()
        found[rel] = data if rel in GROWING else hashlib.sha256(data).digest()
    return found


def assert_nothing_valid_changed(before: dict[str, bytes], after: dict[str, bytes]) -> None:
    for rel, value in before.items():
        assert rel in after, f"{rel} was removed"
        if rel in GROWING:
            assert after[rel].startswith(value), f"{rel} was rewritten, not appended to"
        else:
            assert after[rel] == value, f"{rel} changed"
    new = sorted(set(after) - set(before))
    assert all(NEW_ALLOWED.match(rel) for rel in new), f"unexpected new files {new}"


# --------------------------------------------------------------------------- the cases
def _reader_args(reader: str, target: Path, tmp_path: Path, good: Path | None) -> list[str]:
    return {
        "analyze": ["analyze", str(target), "--no-report"],
        "report": ["report", str(target)],
        "export-hdf5": ["export", str(target), "--format", "hdf5", "--out", str(tmp_path / "x.h5")],
        "export-fits": [
            "export",
            str(target),
            "--format",
            "fits-run",
            "--out",
            str(tmp_path / "x.fits"),
        ],  # fmt: skip
        "compare": ["compare", str(target), str(good)],
        "study-resume": ["study", "--resume", str(target)],
        "import-hdf5": ["import", "--hdf5", str(target), "--out", str(tmp_path / "restored")],
        "import-fits": [
            "import",
            "--fits-run",
            str(target),
            "--out",
            str(tmp_path / "restored"),
            "--no-report",
        ],  # fmt: skip
    }[reader]


@pytest.mark.parametrize("kind, rel, fault, reader", CASES)
def test_damaged_file_is_named_flagged_and_destroys_nothing(
    runs, exports, study_dir, tmp_path, kind, rel, fault, reader
):
    work = tmp_path / "work"
    work.mkdir()
    good = None
    if kind == "export":
        source = exports[rel]
        target = work / source.name
        for path in (source, source.with_name(source.name + ".sha256")):
            (work / path.name).write_bytes(path.read_bytes())
        damaged, watched, name = target, work, source.name
    else:
        target = copy_run(study_dir if kind == "study" else runs[kind], work)
        damaged, watched, name = target / rel, target, rel
        if reader == "compare":
            good = runs[kind]
    inject(damaged, name, fault)
    before = snapshot(watched)

    result = CliRunner().invoke(main, _reader_args(reader, target, tmp_path, good))
    assert result.exit_code != 0, result.output
    assert isinstance(result.exception, SystemExit), f"not a typed error: {result.exception!r}"
    assert "Traceback" not in result.output
    assert name in result.output, f"the error does not name {name}: {result.output}"

    verify = CliRunner().invoke(main, ["verify", str(target)])
    assert verify.exit_code == 1, verify.output
    problems = [line for line in verify.output.splitlines() if line.startswith("  ")]
    assert any(name in line or target.name in line for line in problems), verify.output

    after = snapshot(watched)
    assert_nothing_valid_changed(before, after)
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.fits").exists()
    assert not (tmp_path / "restored").exists()
    if kind not in ("export", "study") and rel != "events.jsonl":
        new_lines = after["events.jsonl"][len(before["events.jsonl"]) :].decode()
        assert "traceback" in new_lines, "the traceback did not go to events.jsonl"
