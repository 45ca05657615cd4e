"""One-file HDF5 copy of a run directory: `station export RUN --format hdf5` writes it,
`station import --hdf5 FILE --out RUN` restores the run directory from it.

The file mirrors the run directory (layout and units in docs/run-format.md, "Run files that
travel"): ``/run.json``, ``/config.toml``, ``/events.jsonl``, ``/results.json`` as text,
``/results/<name>/<key>`` the result arrays, ``/devices/<name>`` the device logs as bytes and
``/steps/NNNNNN`` one group per step with its frames, timestamps, poses and collimator state.
Each step group's ``info_json`` is the step record exactly as stored in the step
file; the typed datasets and attributes beside it are the same values for other tools.

Export reads and writes one step at a time (memory holds one step's frames, whatever the
number of steps; HDF5's metadata cache is capped), into a temp name renamed when complete: a
file under its final name is whole. Restore checks signature, format and every step before the
run directory gets its final name, so bad input never leaves a half-restored run.

Every dataset carries the SHA-256 of its content (attribute ``sha256``: of the UTF-8 text, or of
the array's bytes in C order), ``/checksums.jsonl`` is the run's own index as exported, and a
sidecar ``FILE.sha256`` (sha256sum format) holds the hash of the whole file.
`verify_hdf5` (`station verify FILE`) checks them all; `restore_hdf5` refuses a file that
fails them.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from station.devices import STAGE_AXES
from station.errors import RunFileDamaged, RunFileError
from station.files import (
    INDEX_FILE,
    atomic_write_bytes,
    atomic_write_text,
    dumps,
    file_sha256,
    sha256_hex,
    utc_now_iso,
)
from station.integrity import Index, VerifyReport
from station.runfile import (
    CALIBRATION_FILE,
    CONFIG_FILE,
    EVENTS_FILE,
    HEADER_FILE,
    RESULTS_FILE,
    Run,
    StepRecord,
    run_path,
    software_versions,
)

HDF5_FORMAT = "star-calibration-station/run-hdf5"
HDF5_FORMAT_VERSION = 1
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
AXIS_UNITS: dict[str, str] = {"X": "mm", "Y": "mm", "Z": "mm", "U": "deg", "V": "deg", "W": "deg"}
METADATA_CACHE_BYTES = 4 << 20  # HDF5's metadata cache grows to 32 MB by default: kept flat
_FILE_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")
SIDECAR_SUFFIX = ".sha256"
# What h5py raises on a damaged file (a corrupt B-tree, heap or chunk), besides OSError.
H5_READ_ERRORS = (OSError, KeyError, RuntimeError, ValueError, TypeError, IndexError)


def content_sha256(value: Any) -> str:
    """SHA-256 of what an export holds: UTF-8 text, bytes, or an array's bytes in C order."""
    if isinstance(value, str):
        return sha256_hex(value.encode("utf-8"))
    if isinstance(value, bytes):
        return sha256_hex(value)
    return sha256_hex(np.ascontiguousarray(value).tobytes())


def sidecar_path(path: str | Path) -> Path:
    """The whole-file hash beside an export: ``FILE.sha256``."""
    path = Path(path)
    return path.with_name(path.name + SIDECAR_SUFFIX)


def write_sidecar(path: str | Path) -> Path:
    """Write ``FILE.sha256`` (sha256sum format) for the export `path`."""
    digest, _ = file_sha256(Path(path))
    side = sidecar_path(path)
    atomic_write_text(side, f"{digest}  {Path(path).name}\n")
    return side


def sidecar_problem(path: str | Path) -> str | None:
    """What the sidecar says is wrong with the whole file (None: matches, or no sidecar)."""
    side = sidecar_path(path)
    if not side.is_file():
        return None
    try:
        recorded = side.read_text(encoding="utf-8").split()[0]
    except (OSError, UnicodeDecodeError, IndexError):
        return f"its sidecar {side.name} is unreadable"
    digest, size = file_sha256(Path(path))
    if digest != recorded:
        return f"SHA-256 mismatch against {side.name} ({size} bytes now)"
    return None


def verify_export(
    path: str | Path,
    unit: str,
    kind: str,
    read_errors: tuple[type[Exception], ...],
    check: Callable[[Path, VerifyReport], None],
) -> VerifyReport:
    """`station verify` of one export file (`kind`: "HDF5", "FITS"): the sidecar's whole-file
    hash, then `check(path, report)` of its parts (counted in `unit`). A `RunFileError` or one of
    `read_errors` it raises becomes the report's problem; the sidecar counts as one part."""
    path = Path(path)
    report = VerifyReport(path, unit=unit)
    problem = sidecar_problem(path)
    if problem:
        report.problems.append((path.name, problem))
    try:
        check(path, report)
    except RunFileError as error:
        text = str(error).removeprefix(f"{path}: ").removeprefix(str(path)).strip()
        report.problems.append((path.name, getattr(error, "problem", None) or text or "unreadable"))
    except read_errors as exc:
        report.problems.append((path.name, f"damaged {kind} ({type(exc).__name__}: {exc})"))
    if sidecar_path(path).is_file():
        report.n_files += 1
    return report


def _run_text(run: Run, rel: str) -> str:
    """Text of run file `rel` checked against the index ("" if the run has none)."""
    if not (run.path / rel).exists() and run.index.record(rel) is None:
        return ""
    data = run.read_checked(rel)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RunFileDamaged(run.path / rel, f"not UTF-8 text ({exc})", run.path) from None


# --------------------------------------------------------------------------- shared by exports
def exportable_run(run_dir: str | Path, out: str | Path) -> Run:
    """The run to export; refuses a run being written and an existing output file."""
    run = Run.open(run_dir)
    if run.status() == "running":
        raise RunFileError(
            f"{run.path} is being written by a running process; export it when it has stopped"
        )
    if Path(out).exists():
        raise RunFileError(f"{out} exists; give another --out or remove the file")
    return run


@contextmanager
def written_atomically(out: str | Path) -> Iterator[Path]:
    """Yield a temp path beside `out`; rename it to `out` on success, remove it on error."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def restored_atomically(out: str | Path) -> Iterator[tuple[Path, Path]]:
    """Yield ``(temp folder, run directory)`` for a run restored from one file: the run is
    built in the temp folder beside `out` and renamed to the run directory when complete, so
    bad input never leaves a half-restored run. `out` may not leave its parent folder and must
    be new or an empty folder."""
    out = Path(out)
    run_dir = run_path(out.parent, out.name)
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise RunFileError(f"{run_dir} exists and is not an empty folder; choose another --out")
    tmp = run_dir.with_name(f".{run_dir.name}.tmp-{os.getpid()}")
    try:
        yield tmp, run_dir
        os.replace(tmp, run_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def _pose_vector(pose: dict[str, float] | None) -> np.ndarray:
    """Pose as float64 ``[X, Y, Z, U, V, W]`` (mm, deg); NaN for an axis not given."""
    pose = pose or {}
    return np.array([float(pose.get(axis, np.nan)) for axis in STAGE_AXES], dtype=np.float64)


def _bounded_metadata_cache(f: h5py.File) -> h5py.File:
    """Cap HDF5's metadata cache at `METADATA_CACHE_BYTES`, so memory stays flat per step."""
    config = f.id.get_mdc_config()
    config.set_initial_size = True
    config.min_size = 1 << 20
    config.initial_size = 2 << 20
    config.max_size = METADATA_CACHE_BYTES
    f.id.set_mdc_config(config)
    return f


# --------------------------------------------------------------------------- export
def export_hdf5(run_dir: str | Path, out: str | Path) -> Path:
    """Write run `run_dir` as one HDF5 file `out` (refused if `out` exists); return `out`."""
    run = exportable_run(run_dir, out)
    with written_atomically(out) as tmp, _bounded_metadata_cache(h5py.File(tmp, "w")) as f:
        f.attrs["format"] = HDF5_FORMAT
        f.attrs["format_version"] = HDF5_FORMAT_VERSION
        f.attrs["run_id"] = run.run_id
        f.attrs["procedure"] = run.procedure_name
        f.attrs["status"] = run.status()
        f.attrs["exported_utc"] = utc_now_iso()
        f.attrs["exported_by"] = dumps(software_versions())
        f.attrs["source_dir"] = str(run.path.resolve())
        _text(f, HEADER_FILE, _run_text(run, HEADER_FILE))
        _text(f, CONFIG_FILE, run.config_text())
        _text(f, EVENTS_FILE, _run_text(run, EVENTS_FILE))
        _text(f, RESULTS_FILE, _run_text(run, RESULTS_FILE))
        calibration = _run_text(run, CALIBRATION_FILE)
        if calibration:
            _text(f, CALIBRATION_FILE, calibration)
        if run.index.exists:  # the run's own index, as it was (provenance of every file)
            index_text = (run.path / INDEX_FILE).read_text(encoding="utf-8", errors="replace")
            _text(f, INDEX_FILE, index_text)
            f.attrs["index_lines"] = index_text.count("\n")
        arrays = f.create_group("results")
        for name in run.result_array_names():
            group = arrays.create_group(name)
            for key, value in run.load_array(name).items():
                _write_array(group, key, value)
        devices = f.create_group("devices")
        names = {p.name for p in run.devices_dir.glob("*") if p.is_file()}
        names |= {r.split("/", 1)[1] for r in _recorded(run, "devices/")}
        for name in sorted(names):
            raw = run.read_checked(f"devices/{name}")
            data = devices.create_dataset(name, data=np.frombuffer(raw, "u1"))
            data.attrs["content"] = "bytes of the device log file (UTF-8 text)"
            data.attrs["sha256"] = content_sha256(raw)
        steps = f.create_group("steps")
        n_steps = n_frames = 0
        for record in run.steps():  # one step in memory at a time
            _write_step(steps, record)
            n_steps, n_frames = n_steps + 1, n_frames + record.n_frames
        f.attrs["n_steps"] = n_steps
        f.attrs["n_frames"] = n_frames
    write_sidecar(out)
    return Path(out)


def _recorded(run: Run, prefix: str) -> list[str]:
    from station.integrity import recorded_under

    return recorded_under(run.index, prefix) if run.index.exists else []


def _write_array(group: h5py.Group, key: str, value: np.ndarray) -> None:
    """A result array; numpy text arrays (``<U``) are stored as UTF-8 strings."""
    if value.dtype.kind == "U":
        data = group.create_dataset(key, data=value.astype(object), dtype=h5py.string_dtype())
        data.attrs["numpy_dtype"] = value.dtype.str
    else:
        data = group.create_dataset(key, data=value)
    data.attrs["sha256"] = content_sha256(value)


def _read_array(data: h5py.Dataset, path: Path) -> np.ndarray:
    if "numpy_dtype" in data.attrs:  # UTF-8 bytes back to a numpy text array
        try:
            raw = data[()]
        except H5_READ_ERRORS as exc:
            raise RunFileDamaged(path, f"{data.name} is unreadable ({exc})", path) from None
        text = np.char.decode(np.asarray(raw, dtype=bytes), "utf-8")
        value = text.astype(str(data.attrs["numpy_dtype"]))
        _check_hash(data, value, path)
        return value
    return _read(data, path)


def _text(group: h5py.Group, name: str, text: str) -> h5py.Dataset:
    data = group.create_dataset(name, data=text, dtype=h5py.string_dtype("utf-8"))
    data.attrs["sha256"] = content_sha256(text)
    return data


def _write_step(steps: h5py.Group, record: StepRecord) -> None:
    group = steps.create_group(f"{record.index:06d}")
    _text(group, "info_json", dumps(record.info()))  # a dataset: attributes stop at 64 kB
    group.attrs["index"] = record.index
    group.attrs["label"] = record.label
    group.attrs["role"] = str(record.meta.get("role", ""))
    group.attrs["exposure_ms"] = record.exposure_ms
    group.attrs["t_start_s"] = record.t_start_s
    group.attrs["t_end_s"] = record.t_end_s
    roi = record.roi
    group.attrs["roi_px"] = np.array([roi.col0, roi.row0, roi.width, roi.height], dtype=np.int64)
    n, rows, cols = record.frames.shape
    frames = group.create_dataset(
        "frames", data=record.frames, chunks=(1, rows, cols) if n else None
    )
    frames.attrs["unit"] = "adu"
    frames.attrs["axes"] = ["frame", "row", "col"]
    frames.attrs["sha256"] = content_sha256(record.frames)
    timestamps = group.create_dataset(
        "timestamps_s", data=np.asarray(record.timestamps_s, dtype=np.float64)
    )
    timestamps.attrs["unit"] = "s"
    timestamps.attrs["sha256"] = content_sha256(timestamps[()])
    for name, pose in (
        ("pose_commanded", record.pose_commanded),
        ("pose_readback", record.pose_readback),
    ):
        data = group.create_dataset(name, data=_pose_vector(pose))
        data.attrs["axes"] = list(STAGE_AXES)
        data.attrs["unit"] = [AXIS_UNITS[a] for a in STAGE_AXES]
    collimator = group.create_group("collimator")
    for key, value in record.collimator.items():
        scalar = isinstance(value, (bool, int, float, str))
        collimator.attrs[key] = value if scalar else dumps(value)


# --------------------------------------------------------------------------- restore
def is_hdf5(path: str | Path) -> bool:
    """Whether `path` has the HDF5 signature (at byte 0, or after a user block of 512 * 2^k)."""
    try:
        with open(path, "rb") as stream:
            size = os.fstat(stream.fileno()).st_size
            offset = 0
            while offset + len(HDF5_SIGNATURE) <= size:
                stream.seek(offset)
                if stream.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                    return True
                offset = max(512, 2 * offset)
    except OSError:
        return False
    return False


@contextmanager
def open_hdf5_run(path: str | Path) -> Iterator[h5py.File]:
    """Open a run export for reading; a file that is not one raises `RunFileError`."""
    path = Path(path)
    if not path.is_file():
        raise RunFileError(f"HDF5 file {path} not found; give the file `station export` wrote")
    if not is_hdf5(path):
        raise RunFileError(
            f"{path} is not an HDF5 file (no HDF5 signature); give a file "
            "written by `station export RUN --format hdf5`"
        )
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise RunFileError(
            f"{path} is an unreadable HDF5 file ({exc}); it is truncated or damaged (an "
            "incomplete copy?): copy or export it again"
        ) from None
    with _bounded_metadata_cache(f):
        found = f.attrs.get("format")
        if found != HDF5_FORMAT:
            raise RunFileError(
                f"{path} is an HDF5 file but not a run export of this station (root attribute "
                f"format is {found!r}, expected {HDF5_FORMAT!r}); export runs with "
                "`station export RUN --format hdf5`"
            )
        version = int(f.attrs.get("format_version", 0))
        if version > HDF5_FORMAT_VERSION:
            raise RunFileError(
                f"{path} is run export format {version}, newer than this station reads "
                f"({HDF5_FORMAT_VERSION}); update the station software"
            )
        yield f


def restore_hdf5(path: str | Path, out: str | Path) -> Run:
    """Rebuild the run directory `out` from the run export `path`; return the restored run.

    Header, config, event log, steps, results, result arrays and device logs come back as
    they were exported (the header gains ``imported_from``; the log an ``imported`` event).
    `out` may not leave its parent folder and must not hold anything. The run is built under a
    temp name and renamed when complete, so a damaged file leaves nothing behind.
    """
    path = Path(path)
    problem = sidecar_problem(path) if path.is_file() else None
    if problem:
        raise RunFileDamaged(path, problem, path)
    with restored_atomically(out) as (tmp, run_dir), open_hdf5_run(path) as f:
        try:
            _restore_into(f, path, tmp)
        except H5_READ_ERRORS as exc:
            problem = f"damaged HDF5 ({type(exc).__name__}: {exc})"
            raise RunFileDamaged(path, problem, path) from None
    return Run.open(run_dir)


def _restore_into(f: h5py.File, path: Path, tmp: Path) -> None:
    header = json.loads(_read_text(f, path, HEADER_FILE))
    imported_from = {
        "hdf5": str(path.resolve()),
        "exported_utc": str(f.attrs.get("exported_utc", "")),
        "source_dir": str(f.attrs.get("source_dir", "")),
    }
    config_text = _read_text(f, path, CONFIG_FILE)
    run = Run.create(tmp, {**header, "imported_from": imported_from}, config_text)
    atomic_write_text(run.events_path, _read_text(f, path, EVENTS_FILE))
    results = _read_text(f, path, RESULTS_FILE)
    if results:
        atomic_write_text(run.results_path, results)
    if CALIBRATION_FILE in f:
        atomic_write_text(run.path / CALIBRATION_FILE, _read_text(f, path, CALIBRATION_FILE))
    for name, group in _member(f, path, "results").items():
        run.save_array(name, **{key: _read_array(data, path) for key, data in group.items()})
    for name, data in _member(f, path, "devices").items():
        if not set(name) <= _FILE_NAME_CHARS or name.startswith("."):
            raise RunFileError(f"{path}: device log name {name!r} is not a plain file name")
        atomic_write_bytes(run.devices_dir / name, _read(data, path).tobytes())
    steps = _member(f, path, "steps")
    n_steps = int(f.attrs.get("n_steps", -1))
    names = sorted(steps)
    if names != [f"{k:06d}" for k in range(1, n_steps + 1)]:
        raise RunFileError(
            f"{path}: the file says {n_steps} steps but holds step groups "
            f"{names[:3]}{'...' if len(names) > 3 else ''}; the export is incomplete: export "
            "the run again"
        )
    for name in names:  # one step in memory at a time
        run.write_step(_read_step(steps[name], path))
    with run.open_event_log() as log:
        log.append("imported", source=str(path.resolve()), n_steps=n_steps)


def _member(group: h5py.Group, path: Path, name: str) -> Any:
    try:
        return group[name]
    except KeyError:
        raise RunFileError(
            f"{path}: {group.name.rstrip('/')}/{name} is missing; the file is not a complete run "
            "export: export the run again"
        ) from None


def _read(data: h5py.Dataset, path: Path) -> Any:
    """All of dataset `data`, checked against its ``sha256``; a damaged dataset raises."""
    try:
        value = data[()]
    except H5_READ_ERRORS as exc:
        raise RunFileDamaged(
            path, f"{data.name} is unreadable ({exc}); the file is damaged: export it again", path
        ) from None
    _check_hash(data, value, path)
    return value


def _check_hash(data: h5py.Dataset, value: Any, path: Path) -> None:
    recorded = data.attrs.get("sha256")
    if recorded is not None and content_sha256(value) != str(recorded):
        raise RunFileDamaged(path, f"{data.name}: SHA-256 mismatch (altered since export)", path)


def _read_text(group: h5py.Group, path: Path, name: str) -> str:
    data = _member(group, path, name)
    try:
        text = data.asstr()[()]
    except H5_READ_ERRORS as exc:
        raise RunFileDamaged(path, f"{data.name} is not readable text ({exc})", path) from None
    _check_hash(data, text, path)
    return text


def _read_step(group: h5py.Group, path: Path) -> StepRecord:
    where = f"{path}: step {group.name}"
    try:
        info = json.loads(_read_text(group, path, "info_json"))
    except json.JSONDecodeError as exc:
        raise RunFileError(f"{where}: info_json is not valid JSON ({exc})") from None
    frames = _read(_member(group, path, "frames"), path)
    timestamps_s = _read(_member(group, path, "timestamps_s"), path)
    if frames.dtype != np.uint16 or frames.ndim != 3 or timestamps_s.shape != frames.shape[:1]:
        raise RunFileError(
            f"{where}: frames {frames.dtype} {frames.shape} with {timestamps_s.shape} timestamps; "
            "a step holds uint16 [n, rows, cols] frames and n timestamps"
        )
    try:
        return StepRecord.from_info(info, frames, timestamps_s)
    except (KeyError, TypeError, ValueError) as exc:
        raise RunFileError(f"{where}: info_json lacks {exc}; the export is damaged") from None


# --------------------------------------------------------------------------- verify
def verify_hdf5(path: str | Path) -> VerifyReport:
    """`station verify FILE.h5`: the sidecar's whole-file hash, every dataset against its
    ``sha256``, the step groups against ``n_steps`` and the exported index line by line."""
    return verify_export(path, "parts", "HDF5", H5_READ_ERRORS, _verify_file)


def _verify_file(path: Path, report: VerifyReport) -> None:
    with open_hdf5_run(path) as f:
        _verify_datasets(f, path, report)


def _verify_datasets(f: h5py.File, path: Path, report: VerifyReport) -> None:
    names: list[str] = []
    f.visit(names.append)
    hashed = 0
    for name in names:
        item = f[name]
        if not isinstance(item, h5py.Dataset) or "sha256" not in item.attrs:
            continue
        hashed += 1
        try:
            if "numpy_dtype" in item.attrs:
                _read_array(item, path)
            elif item.dtype.kind == "O":
                _read_text(f, path, name)
            else:
                _read(item, path)
        except RunFileDamaged as error:
            report.problems.append((path.name, error.problem))
    report.n_files += hashed
    if not hashed:
        report.indexed = False
        return
    steps = f.get("steps")
    n_steps = int(f.attrs.get("n_steps", -1))
    found = sorted(steps) if steps is not None else []
    if found != [f"{k:06d}" for k in range(1, n_steps + 1)]:
        report.problems.append((path.name, f"{len(found)} step groups where n_steps = {n_steps}"))
    if INDEX_FILE in f:
        lines = _read_text(f, path, INDEX_FILE).splitlines()
        bad = [k + 1 for k, line in enumerate(lines) if Index.parse_line(line) is None]
        if bad:
            report.problems.append((f"{path.name}:/{INDEX_FILE}", f"line {bad[0]} malformed"))
        if len(lines) < int(f.attrs.get("index_lines", 0)):
            report.problems.append(
                (
                    f"{path.name}:/{INDEX_FILE}",
                    f"{len(lines)} lines, {f.attrs['index_lines']} exported",
                )
            )


__all__ = [
    "HDF5_FORMAT",
    "HDF5_FORMAT_VERSION",
    "export_hdf5",
    "exportable_run",
    "is_hdf5",
    "open_hdf5_run",
    "restore_hdf5",
    "verify_hdf5",
    "write_sidecar",
    "written_atomically",
]
