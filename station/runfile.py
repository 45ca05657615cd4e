"""Run directory: crash-safe storage of one procedure run (layout in docs/run-format.md).

```
RUN/run.json          header (written once, atomically)
RUN/config.toml       resolved config text
RUN/events.jsonl      append-only event log, one JSON object per line, fsync'd per line
RUN/steps/NNNNNN.npz  one file per finished step (1-based), temp name -> fsync -> rename
RUN/devices/          byte logs of the device links (written by the bench)
RUN/results.json      {procedure_name: section}, written atomically
RUN/results/*.npz     result arrays, written atomically
RUN/report/           report files (station.report)
RUN/checksums.jsonl   append-only index: the SHA-256 of every file written (station.integrity)
```

A step is stored when its file exists under its final name: the content is fsync'd before the
rename, so a file under a final name is always complete. Runs are data, never code: every file is
JSON or an ``.npz`` read with ``allow_pickle=False``.

Frames in step files are ``uint16 [frame, row, col]``; timestamps are seconds on the bench clock.
The file primitives (atomic writes, JSON helpers) are in `station.files`; this module holds the
runs: `Run`, its steps and event log, status and writer liveness, and the listing.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import io
import json
import os
import platform
import re
import secrets
import shutil
import socket
import tomllib
import traceback
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from station import integrity
from station.config import BenchConfig, load_config_text
from station.devices import Roi
from station.errors import RunFileDamaged, RunFileError
from station.files import (
    INDEX_FILE,
    append_index,
    atomic_write_bytes,
    atomic_write_npz,
    atomic_write_text,
    dumps,
    fsync_dir,
    index_time,
    is_tmp_name,
    json_normalise,
    last_byte,
    record_removed,
    record_written,
    sha256_hex,
    utc_now_iso,
)

RUN_FORMAT = "star-calibration-station/run"
RUN_FORMAT_VERSION = 1
STATUSES: tuple[str, ...] = ("success", "aborted", "failed", "crashed", "running")
STOP_STATUSES: tuple[str, ...] = ("success", "aborted", "failed")

HEADER_FILE = "run.json"
CONFIG_FILE = "config.toml"
EVENTS_FILE = "events.jsonl"
RESULTS_FILE = "results.json"
LOCK_FILE = ".lock"
STEPS_DIR = "steps"
DEVICES_DIR = "devices"
RESULTS_DIR = "results"
REPORT_DIR = "report"
PREVIOUS_DIR = "previous"  # results/previous/NNN/: earlier results a re-analysis replaced
CALIBRATION_FILE = "calibration.json"
# Files an analysis writes in the run folder itself (not through `Run`): kept on a failure.
ANALYSIS_FILES_IN_PLACE: tuple[str, ...] = (CALIBRATION_FILE,)

_STEP_NAME = re.compile(r"^(\d{6})\.npz$")
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")
_ARRAY_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._-]*$")


# --------------------------------------------------------------------------- identity
def software_versions() -> dict[str, str]:
    """Versions of python, numpy, the station distribution and the platform."""
    try:
        station_version = metadata.version("star-calibration-station")
    except metadata.PackageNotFoundError:
        station_version = "unknown (not installed)"
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "station": station_version,
        "platform": platform.platform(),
    }


def boot_id() -> str:
    """Identity of the current boot (Linux), or "" where the OS does not tell."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _process_start_ticks(pid: int) -> int | None:
    """Start time of `pid` in clock ticks since boot (Linux), None if unknown or not alive."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    if fields[0] in ("Z", "X"):  # zombie or dead: the process has ended
        return None
    return int(fields[19])


def process_identity() -> dict[str, Any]:
    """pid, host, boot id and process start time, recorded in the ``start`` event."""
    pid = os.getpid()
    return {
        "pid": pid,
        "host": socket.gethostname(),
        "boot_id": boot_id(),
        "proc_start_ticks": _process_start_ticks(pid),
    }


def _process_alive(start_event: Mapping[str, Any]) -> bool:
    """Whether the process a ``start`` event of this host records is still the one running."""
    pid = int(start_event.get("pid", -1))
    if pid <= 0:
        return False
    recorded_boot = start_event.get("boot_id") or ""
    if recorded_boot and boot_id() and recorded_boot != boot_id():
        return False
    if Path("/proc").is_dir() and Path("/proc/self/stat").exists():
        ticks = _process_start_ticks(pid)
        if ticks is None:
            return False
        recorded = start_event.get("proc_start_ticks")
        return recorded is None or int(recorded) == ticks
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# --------------------------------------------------------------------------- names
def safe_run_name(name: str) -> str:
    """A run folder name that cannot escape its output folder.

    Every character outside ``[A-Za-z0-9._-]`` (slashes included) becomes ``-``; leading dots
    and dashes are stripped, so ``..``, ``/abs`` and hidden names are impossible.
    """
    cleaned = _SAFE_NAME.sub("-", name).strip("-").lstrip(".-")
    if not cleaned:
        raise RunFileError(
            f"run name {name!r} has no usable characters; use letters, digits, '.', '_' or '-'"
        )
    return cleaned[:120]


def new_run_id(procedure_name: str, now: _dt.datetime | None = None) -> str:
    """``YYYYmmddTHHMMSSZ-<procedure>-<6 hex>``: sortable by time, unique."""
    stamp = (now or _dt.datetime.now(_dt.UTC)).strftime("%Y%m%dT%H%M%SZ")
    return safe_run_name(f"{stamp}-{procedure_name}-{secrets.token_hex(3)}")


def run_path(output_dir: str | Path, name: str) -> Path:
    """Path of run `name` inside `output_dir`, sanitised and checked to stay inside it."""
    base = Path(output_dir).resolve()
    path = (base / safe_run_name(name)).resolve()
    if path.parent != base:
        raise RunFileError(f"run name {name!r} would leave the output folder {base}")
    return path


# --------------------------------------------------------------------------- step records
_ARRAYS = ("frames", "timestamps_s")  # the fields of a StepRecord stored beside its info


@dataclass
class StepRecord:
    """One stored acquisition step.

    `frames` is ``uint16 [n, rows, cols]`` of the window `roi`; `timestamps_s` one per frame
    (bench clock); poses in mm/deg by axis name; `collimator` is the read-back
    `CollimatorStatus` as a dict; `request` is the planned step (JSON form) that produced it;
    `t_start_s`/`t_end_s` are bench-clock times around the whole step.
    """

    index: int
    label: str
    meta: dict[str, Any]
    pose_commanded: dict[str, float] | None
    pose_readback: dict[str, float]
    frames: np.ndarray
    timestamps_s: np.ndarray
    roi: Roi
    collimator: dict[str, Any]
    exposure_ms: float
    t_start_s: float
    t_end_s: float
    request: dict[str, Any] = field(default_factory=dict)
    camera_meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    def mean_frame(self) -> np.ndarray:
        """Average frame, float64 ADU ``[row, col]``."""
        return self.frames.astype(np.float64).mean(axis=0)

    def info(self) -> dict[str, Any]:
        """Every field but the arrays (`frames`, `timestamps_s`), in field order, JSON-ready
        (the window as ``[col0, row0, width, height]``)."""
        info = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in _ARRAYS}
        info["roi"] = [self.roi.col0, self.roi.row0, self.roi.width, self.roi.height]
        return info

    @classmethod
    def from_info(
        cls, info: Mapping[str, Any], frames: np.ndarray, timestamps_s: np.ndarray
    ) -> StepRecord:
        col0, row0, width, height = (int(v) for v in info["roi"])
        return cls(
            index=int(info["index"]),
            label=str(info["label"]),
            meta=dict(info["meta"]),
            pose_commanded=info["pose_commanded"],
            pose_readback=dict(info["pose_readback"]),
            frames=frames,
            timestamps_s=timestamps_s,
            roi=Roi(col0, row0, width, height),
            collimator=dict(info["collimator"]),
            exposure_ms=float(info["exposure_ms"]),
            t_start_s=float(info["t_start_s"]),
            t_end_s=float(info["t_end_s"]),
            request=dict(info.get("request", {})),
            camera_meta=dict(info.get("camera_meta", {})),
        )

    def normalised(self) -> StepRecord:
        """This record with its metadata exactly as it reads back from a step file."""
        return StepRecord.from_info(json_normalise(self.info()), self.frames, self.timestamps_s)


# --------------------------------------------------------------------------- event log
class EventLog:
    """Append-only JSON-lines log; every line is flushed and fsync'd before `append` returns."""

    def __init__(self, path: Path) -> None:
        self.path = path
        needs_newline = path.exists() and path.stat().st_size > 0 and last_byte(path) != b"\n"
        self._file = open(path, "a", encoding="utf-8")
        if needs_newline:  # a crash cut the last line: end it so it stays one bad line
            self._file.write("\n")

    def append(self, event: str, **fields: Any) -> dict[str, Any]:
        """Append one event ``{"event": event, "t_utc": ..., **fields}`` durably; return it."""
        record = {"event": event, "t_utc": utc_now_iso(), **fields}
        self._file.write(dumps(record) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        return record

    def close(self) -> None:
        """Close the log and record the grown files of its run in the run's checksum index."""
        self._file.close()
        root = self.path.parent
        integrity.record_growing(root, integrity.growing_files(root))

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def scan_events(path: Path) -> tuple[list[dict[str, Any]], int]:
    """Events of a log, and how many non-blank lines are not JSON events (skipped).

    A torn line is what a writer killed mid-line leaves, or the line a live writer is
    appending at this very moment; either way it is skipped, never an error.
    """
    if not path.exists():
        return [], 0
    return parse_events(path.read_bytes())


def parse_events(data: bytes) -> tuple[list[dict[str, Any]], int]:
    """Events of the bytes of a log, and how many non-blank lines are not JSON events."""
    events, torn = [], 0
    for line in data.decode("utf-8", errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            torn += 1
            continue
        if isinstance(event, dict) and "event" in event:
            events.append(event)
        else:
            torn += 1
    return events, torn


def read_events(path: Path) -> list[dict[str, Any]]:
    """Events of a log; lines a crash left incomplete (not valid JSON) are skipped."""
    return scan_events(path)[0]


# --------------------------------------------------------------------------- status
@dataclass(frozen=True)
class RunState:
    """Where a run stands, read from its event log (docs/run-format.md, "Status").

    `status` is one of STATUSES; `message` the stop record's message, or why there is none.
    `start`/`stop` are the latest ``start`` event and its ``stop`` (None if absent);
    `reanalysis` the latest ``analysis`` event written after that stop (`station analyze`).
    `modelled_s` is the modelled lab duration of the whole plan (first start), `wall_elapsed_s`
    the wall-clock time of the acquisitions summed over every execution (resumes).
    """

    status: str
    message: str
    start: dict[str, Any] | None = None
    stop: dict[str, Any] | None = None
    reanalysis: dict[str, Any] | None = None
    modelled_s: float | None = None
    wall_elapsed_s: float | None = None

    @property
    def host(self) -> str:
        """Host that wrote the latest start ("" if unknown)."""
        return str((self.start or {}).get("host") or "")


def run_state(events: Sequence[Mapping[str, Any]]) -> RunState:
    """The state of a run from its events (in log order).

    The latest ``start`` decides: its ``stop`` gives success, aborted or failed; without one
    the run is ``running`` only while the recorded process of this host is alive (same boot,
    pid and process start time), else ``crashed``. A start recorded on another host cannot be
    checked from here and reads ``crashed`` (the message names the host). No start: crashed.
    """
    modelled_s = wall_s = None
    start_at = None
    for i, event in enumerate(events):
        if event.get("event") == "start":
            start_at = i
            if modelled_s is None and _is_number(event.get("estimated_s")):
                modelled_s = float(event["estimated_s"])
        elif event.get("event") == "stop" and _is_number(event.get("wall_elapsed_s")):
            wall_s = (wall_s or 0.0) + float(event["wall_elapsed_s"])
    times = {"modelled_s": modelled_s, "wall_elapsed_s": wall_s}
    if start_at is None:
        message = "no start event in events.jsonl: the run never started or was not saved"
        return RunState("crashed", message, **times)
    start = dict(events[start_at])
    stop, reanalysis = None, None
    for event in events[start_at + 1 :]:
        if event.get("event") == "stop" and event.get("status") in STOP_STATUSES:
            stop, reanalysis = dict(event), None
        elif event.get("event") == "analysis" and stop is not None:
            reanalysis = dict(event)
    if stop is not None:
        message = str(stop.get("message") or "")
        return RunState(str(stop["status"]), message, start, stop, reanalysis, **times)
    host = str(start.get("host") or "")
    pid = start.get("pid", "?")
    if host and host != socket.gethostname():
        message = (
            f"no stop event; written on host {host} (pid {pid}), which cannot be checked from "
            "here: the run crashed there unless it is still running"
        )
        return RunState("crashed", message, start, **times)
    if _process_alive(start):
        return RunState("running", f"no stop event yet: pid {pid} is writing it", start, **times)
    message = f"no stop event: the writing process (pid {pid}) is gone; resume with --resume"
    return RunState("crashed", message, start, **times)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _in_run(name: str) -> property:
    """A read-only `Run` property: the `Path` of its file or folder `name`."""
    return property(lambda run: run.path / name, doc=f"the run's ``{name}`` (a Path)")


# --------------------------------------------------------------------------- the run
class Run:
    """A run directory. Make with `Run.create` (new) or `Run.open` (existing).

    Every read of a run file is checked against the run's checksum index when the index
    records the file (`station.integrity`): a missing, truncated or altered file raises
    `RunFileDamaged` naming it.
    """

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.path = path
        self.header = header
        self.index = integrity.Index(path)

    # ---- construction
    @classmethod
    def create(cls, path: str | Path, header: Mapping[str, Any], config_text: str = "") -> Run:
        """Make a new run directory with its checksum index, header and config; refuses an
        existing run."""
        path = Path(path)
        if (path / HEADER_FILE).exists():
            raise RunFileError(
                f"{path} already holds a run; resume it (--resume) or choose another run name"
            )
        path.mkdir(parents=True, exist_ok=True)
        for sub in (STEPS_DIR, DEVICES_DIR, RESULTS_DIR, REPORT_DIR):
            (path / sub).mkdir(exist_ok=True)
        full = {"format": RUN_FORMAT, "format_version": RUN_FORMAT_VERSION, **header}
        json_normalise(full)  # fail before writing anything if the header is not JSON
        create_index(path)
        atomic_write_text(path / CONFIG_FILE, config_text)
        atomic_write_text(path / HEADER_FILE, dumps(full, indent=2) + "\n")
        return cls(path, full)

    @classmethod
    def open(cls, path: str | Path) -> Run:
        """Open an existing run directory (reads and checks the header only)."""
        path = Path(path)
        header_path = path / HEADER_FILE
        index = integrity.Index(path)
        if not header_path.is_file() and not (index.exists and index.record(HEADER_FILE)):
            raise RunFileError(f"{path} is not a run directory (no {HEADER_FILE}); check the path")
        data = integrity.read_checked(path, HEADER_FILE, index)
        try:
            header = json.loads(data.decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RunFileDamaged(header_path, f"not valid JSON ({exc})", path) from None
        if not isinstance(header, dict) or header.get("format") != RUN_FORMAT:
            raise RunFileError(f"{header_path} is not a run header of this station")
        problems = _header_type_problems(header)
        if problems:
            raise RunFileDamaged(header_path, f"wrong types: {'; '.join(problems)}", path)
        if int(header.get("format_version", 0)) > RUN_FORMAT_VERSION:
            raise RunFileError(
                f"{path} uses run format {header['format_version']}, newer than this station "
                f"reads ({RUN_FORMAT_VERSION}); update the station software"
            )
        run = cls(path, header)
        run.index = index
        return run

    def read_checked(self, rel: str) -> bytes:
        """The bytes of run file `rel` (relative path), checked against the index."""
        return integrity.read_checked(self.path, rel, self.index)

    # ---- header
    @property
    def run_id(self) -> str:
        return str(self.header.get("run_id", self.path.name))

    @property
    def procedure_name(self) -> str:
        return str(self.header.get("procedure", {}).get("name", ""))

    @property
    def params(self) -> dict[str, Any]:
        """Stored parameters ``{name: {"value": v, "unit": u}}``."""
        return dict(self.header.get("params", {}))

    def config_text(self) -> str:
        """The resolved config text (config.toml); a missing or damaged file raises."""
        data = self.read_checked(CONFIG_FILE)
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError as exc:
            problem = f"not UTF-8 text ({exc})"
            raise RunFileDamaged(self.path / CONFIG_FILE, problem, self.path) from None

    def bench_config(self) -> BenchConfig:
        """The bench config this run was made with (config.toml), read back as it was written:
        runs are data, so its ``[acceptance]`` is not checked against today's procedures."""
        return load_config_text(self.config_text(), f"{self.path}/{CONFIG_FILE}")

    steps_dir = _in_run(STEPS_DIR)
    devices_dir = _in_run(DEVICES_DIR)
    results_dir = _in_run(RESULTS_DIR)
    report_dir = _in_run(REPORT_DIR)

    # ---- steps
    def step_path(self, index: int) -> Path:
        return self.steps_dir / f"{index:06d}.npz"

    def _stored_indices(self) -> list[int]:
        if not self.steps_dir.is_dir():
            return []
        found = []
        for entry in os.scandir(self.steps_dir):
            match = _STEP_NAME.match(entry.name)
            if match:
                found.append(int(match.group(1)))
        return sorted(found)

    @property
    def n_steps(self) -> int:
        """Number of stored steps: the unbroken run of step files 1, 2, ... .

        With a checksum index, a step file the index records but that is gone still counts
        (reading it raises `RunFileDamaged`): a deleted step is a damaged run, not a short one.
        """
        present = set(self._stored_indices())
        if self.index.exists:
            for rel in integrity.recorded_under(self.index, f"{STEPS_DIR}/"):
                match = _STEP_NAME.match(rel.split("/", 1)[1])
                if match:
                    present.add(int(match.group(1)))
        n = 0
        for index in sorted(present):
            if index != n + 1:
                break
            n = index
        return n

    def step(self, index: int) -> StepRecord:
        """Stored step `index` (1-based)."""
        path = self.step_path(index)
        rel = f"{STEPS_DIR}/{path.name}"
        if not path.is_file() and self.index.record(rel) is None:
            raise RunFileError(f"{self.path}: step {index} is not stored ({path.name} missing)")
        data = self.read_checked(rel)
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                info = json.loads(str(npz["info"]))
                frames = npz["frames"]
                timestamps_s = npz["timestamps_s"]
            return StepRecord.from_info(info, frames, timestamps_s)
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            problem = f"unreadable as a step file ({type(exc).__name__}: {exc})"
            raise RunFileDamaged(path, problem, self.path) from None

    def steps(self) -> Iterator[StepRecord]:
        """Stored steps in order, loaded one at a time."""
        for index in range(1, self.n_steps + 1):
            yield self.step(index)

    def write_step(self, record: StepRecord) -> Path:
        """Store `record` atomically as ``steps/NNNNNN.npz`` (recorded in the index)."""
        if record.frames.dtype != np.uint16 or record.frames.ndim != 3:
            raise RunFileError(
                f"step {record.index}: frames must be uint16 [n, rows, cols], got "
                f"{record.frames.dtype} {record.frames.shape}"
            )
        path = self.step_path(record.index)
        atomic_write_npz(
            path,
            {
                "frames": record.frames,
                "timestamps_s": np.asarray(record.timestamps_s, dtype=np.float64),
                "info": np.array(dumps(record.info())),
            },
        )
        return path

    def discard_incomplete(self) -> list[Path]:
        """Remove temp files and step files past the unbroken prefix (before a resume).

        The removals are recorded in the index; a stored step file without its index line (a
        kill between its rename and the index append) is recorded now.
        """
        removed = []
        n = self.n_steps
        for folder in (self.path, self.steps_dir, self.results_dir):
            if not folder.is_dir():
                continue
            for entry in folder.iterdir():
                is_tmp = is_tmp_name(entry.name)
                match = _STEP_NAME.match(entry.name) if folder == self.steps_dir else None
                if entry.is_file() and (is_tmp or (match and int(match.group(1)) > n)):
                    entry.unlink()
                    removed.append(entry)
                    if not is_tmp:
                        record_removed(entry)
        if self.index.exists:
            for index in range(1, n + 1):
                path = self.step_path(index)
                if path.is_file() and self.index.record(f"{STEPS_DIR}/{path.name}") is None:
                    record_written(path)
        return removed

    # ---- events and status
    events_path = _in_run(EVENTS_FILE)

    def events(self) -> list[dict[str, Any]]:
        """The events of the log (torn lines skipped); a log that the index records and that
        is missing or altered raises `RunFileDamaged`."""
        if not self.events_path.exists() and self.index.record(EVENTS_FILE) is None:
            return []
        return parse_events(self.read_checked(EVENTS_FILE))[0]

    def open_event_log(self) -> EventLog:
        return EventLog(self.events_path)

    @contextmanager
    def writer_lock(self) -> Iterator[None]:
        """Exclusive lock of the run for one writing process (``.lock``, flock); else raises."""
        with open(self.path / LOCK_FILE, "a") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunFileError(
                    f"{self.path} is being written by another process; wait for it to stop"
                ) from None
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def state(self) -> RunState:
        """Status, stop record and timings from the event log (`run_state`)."""
        return run_state(self.events())

    def last_stop(self) -> dict[str, Any] | None:
        """The stop event of the latest start, None if that start has none."""
        return self.state().stop

    def status(self) -> str:
        """success | aborted | failed (stop record), running (writer alive) or crashed."""
        return self.state().status

    # ---- results
    results_path = _in_run(RESULTS_FILE)

    def _staging(self) -> _Staging | None:
        return _STAGING.get(self.path.resolve())

    def read_results(self) -> dict[str, Any]:
        """results.json as a dict ({} if none yet); during `results_update`, the staged one."""
        staging = self._staging()
        if staging is not None and (staging.folder / RESULTS_FILE).is_file():
            return json.loads((staging.folder / RESULTS_FILE).read_text(encoding="utf-8"))
        if not self.results_path.exists() and self.index.record(RESULTS_FILE) is None:
            return {}
        data = self.read_checked(RESULTS_FILE)
        try:
            results = json.loads(data.decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RunFileDamaged(self.results_path, f"not valid JSON ({exc})", self.path) from None
        if not isinstance(results, dict) or not all(isinstance(v, dict) for v in results.values()):
            raise RunFileDamaged(
                self.results_path,
                "wrong types: results.json maps each procedure name to a JSON object",
                self.path,
            )
        return results

    def write_results(self, name: str, section: Mapping[str, Any]) -> None:
        """Set ``results.json[name] = section`` (atomic rewrite of the whole file).

        Inside `results_update` the new file is staged. An error section never replaces a
        valid section: it goes to ``results/failed-<utc>.json`` instead.
        """
        # a results.json that is gone holds nothing to keep; a damaged one raises
        staging = self._staging()
        staged = staging is not None and (staging.folder / RESULTS_FILE).is_file()
        results = self.read_results() if self.results_path.exists() or staged else {}
        clean = json_normalise(dict(section))
        is_error = set(clean) == {"error"}
        if staging is not None and is_error:
            staging.error = clean["error"]
        previous = results.get(name)
        if staging is None and is_error and previous and "error" not in previous:
            self.write_failure(name, clean["error"])
            return
        results[name] = clean
        folder = staging.folder if staging is not None else self.path
        atomic_write_text(folder / RESULTS_FILE, dumps(results, indent=2) + "\n")

    def write_failure(self, name: str, error: Mapping[str, Any]) -> Path:
        """Record a failed analysis as ``results/failed-<utc>.json`` (beside the results)."""
        self.results_dir.mkdir(exist_ok=True)
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")
        path = self.results_dir / f"failed-{stamp}.json"
        record = {"procedure": name, "failed_utc": utc_now_iso(), "error": dict(error)}
        atomic_write_text(path, dumps(record, indent=2) + "\n")
        return path

    def save_array(self, name: str, **arrays: np.ndarray) -> Path:
        """Store result arrays as ``results/<name>.npz`` (atomic); numeric arrays only."""
        if not _ARRAY_NAME.match(name):
            raise RunFileError(f"result array name {name!r}: use letters, digits, '.', '_', '-'")
        self.results_dir.mkdir(exist_ok=True)
        clean = {key: np.asarray(value) for key, value in arrays.items()}
        for key, value in clean.items():
            if value.dtype == object:
                raise RunFileError(f"result array {name}.{key} has dtype object; runs hold data")
        staging = self._staging()
        folder = staging.folder if staging is not None else self.results_dir
        path = folder / f"{name}.npz"
        atomic_write_npz(path, clean)
        return path

    def load_array(self, name: str) -> dict[str, np.ndarray]:
        """Result arrays ``results/<name>.npz`` (staged ones first during `results_update`)."""
        staging = self._staging()
        if staging is not None and (staging.folder / f"{name}.npz").is_file():
            with np.load(staging.folder / f"{name}.npz", allow_pickle=False) as npz:
                return {key: npz[key] for key in npz.files}
        rel = f"{RESULTS_DIR}/{name}.npz"
        path = self.path / rel
        if not path.is_file() and self.index.record(rel) is None:
            raise RunFileError(f"{self.path}: no result arrays {name!r}; run `station analyze`")
        data = self.read_checked(rel)
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                return {key: npz[key] for key in npz.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            problem = f"unreadable as result arrays ({type(exc).__name__}: {exc})"
            raise RunFileDamaged(path, problem, self.path) from None

    def result_array_names(self) -> list[str]:
        """Names of the stored result arrays (``results/<name>.npz``; recorded ones included)."""
        names = (
            {p.stem for p in self.results_dir.glob("*.npz")} if self.results_dir.is_dir() else set()
        )
        for rel in integrity.recorded_under(self.index, f"{RESULTS_DIR}/"):
            parts = rel.split("/")
            if len(parts) == 2 and parts[1].endswith(".npz"):
                names.add(parts[1][: -len(".npz")])
        return sorted(names)

    def check_readable(self, steps: bool = False) -> None:
        """Read every file a reader of this run's results reads: config.toml (as TOML), the
        event log, results.json, each result array (and every step with `steps`). The first
        that is missing, altered or unreadable raises `RunFileDamaged` naming it."""
        try:
            tomllib.loads(self.config_text())
        except tomllib.TOMLDecodeError as exc:
            problem = f"not valid TOML ({exc})"
            raise RunFileDamaged(self.path / CONFIG_FILE, problem, self.path) from None
        self.events()
        self.read_results()
        for name in self.result_array_names():
            self.load_array(name)
        if steps:
            for index in range(1, self.n_steps + 1):
                self.step(index)

    @contextmanager
    def results_update(self, name: str) -> Iterator[None]:
        """Re-analysis that never destroys a valid result (`station analyze`).

        Inside the block, `write_results` and `save_array` (of any `Run` of this folder in
        this process) write to a hidden staging folder. When the block ends well and no error
        section was written, the replaced results (results.json, results/*.npz and the files
        an analysis writes in place, `ANALYSIS_FILES_IN_PLACE`) move to
        ``results/previous/NNN/`` and the staged ones take their place. When it raises (or
        wrote an error section), the staged files are dropped, files written in place are put
        back, and the failure is recorded as ``results/failed-<utc>.json``; the exception
        propagates.
        """
        key = self.path.resolve()
        if key in _STAGING:
            raise RunFileError(f"{self.path}: a results update is already in progress")
        folder = self.results_dir / f".staging-{os.getpid()}"
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        staging = _Staging(folder)
        kept = {
            rel: ((self.path / rel).read_bytes(), self.index.record(rel))
            for rel in ANALYSIS_FILES_IN_PLACE
            if (self.path / rel).is_file()
        }
        _STAGING[key] = staging
        try:
            yield
        except BaseException as exc:
            del _STAGING[key]
            error = staging.error or {
                "type": type(exc).__name__,
                "message": str(exc),
                "traceback": traceback.format_exc(),
            }
            self._roll_back(folder, kept)
            self.write_failure(name, error)
            raise
        del _STAGING[key]
        if staging.error is not None:
            self._roll_back(folder, kept)
            self.write_failure(name, staging.error)
            return
        self._commit(folder, kept)

    def _roll_back(self, folder: Path, kept: Mapping[str, _Kept]) -> None:
        shutil.rmtree(folder, ignore_errors=True)
        for rel in ANALYSIS_FILES_IN_PLACE:
            path = self.path / rel
            if rel in kept:
                data, record = kept[rel]
                if not path.is_file() or path.read_bytes() != data:
                    atomic_write_bytes(path, data, record=False)
                    _record_copy(self, rel, record, data)
            elif path.is_file():  # written by the failed analysis where there was none
                path.unlink()
                record_removed(path)

    def _commit(self, folder: Path, kept: Mapping[str, _Kept]) -> None:
        """Move the replaced results to results/previous/NNN/, the staged ones into place."""
        old = [RESULTS_FILE] if self.results_path.is_file() else []
        old += [f"{RESULTS_DIR}/{p.name}" for p in sorted(self.results_dir.glob("*.npz"))]
        rewritten = [
            rel
            for rel, (data, _) in kept.items()
            if not (self.path / rel).is_file() or (self.path / rel).read_bytes() != data
        ]
        if old or rewritten:
            number = _next_previous(self.results_dir / PREVIOUS_DIR)
            target = f"{RESULTS_DIR}/{PREVIOUS_DIR}/{number:03d}"
            for rel in old:
                integrity.move_recorded(self.path, rel, f"{target}/{rel}", self.index)
            for rel in rewritten:
                data, record = kept[rel]
                dst = self.path / target / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_bytes(dst, data, record=False)
                _record_copy(self, f"{target}/{rel}", record, data)
        for path in sorted(folder.iterdir()):
            dst = (
                self.path / RESULTS_FILE
                if path.name == RESULTS_FILE
                else self.results_dir / path.name
            )
            os.replace(path, dst)
            record_written(dst)
        fsync_dir(self.results_dir)
        shutil.rmtree(folder, ignore_errors=True)


_Kept = tuple[bytes, "integrity.Record | None"]  # a file's bytes and record before an analysis


@dataclass
class _Staging:
    """A results update in progress: its staging folder and the error section, if any."""

    folder: Path
    error: dict[str, Any] | None = None


_STAGING: dict[Path, _Staging] = {}


def _next_previous(folder: Path) -> int:
    """The next free number of ``results/previous/NNN``."""
    numbers = [int(p.name) for p in folder.glob("[0-9][0-9][0-9]")] if folder.is_dir() else []
    return max(numbers, default=0) + 1


def _record_copy(run: Run, rel: str, previous: integrity.Record | None, data: bytes) -> None:
    """Record `rel`, a copy of an earlier file's bytes `data`: with the earlier file's record
    when it had one (so a damaged file stays damaged in the index), else by its hash."""
    if not run.index.exists:
        return
    if previous is not None:
        record = {**previous.as_json(), "path": rel}
    else:
        digest = sha256_hex(data)
        record = {"path": rel, "sha256": digest, "size_bytes": len(data)}
        record["written_utc"] = index_time()
    append_index(run.path, record)


def create_index(path: Path) -> None:
    """Start the (empty) checksum index of a new run folder, durably."""
    index = Path(path) / INDEX_FILE
    if not index.exists():
        with open(index, "a", encoding="utf-8") as f:
            f.flush()
            os.fsync(f.fileno())
        fsync_dir(Path(path))


def _header_type_problems(header: Mapping[str, Any]) -> list[str]:
    """Keys of a run header whose JSON type is wrong (readers rely on these)."""
    expected = {
        "run_id": str,
        "procedure": dict,
        "params": dict,
        "created_utc": str,
        "format_version": int,
    }
    problems = [
        f"{key} is {type(header[key]).__name__}, expected {kind.__name__}"
        for key, kind in expected.items()
        if key in header and not isinstance(header[key], kind)
    ]
    procedure = header.get("procedure")
    if isinstance(procedure, dict) and not isinstance(procedure.get("name", ""), str):
        problems.append("procedure.name is not a string")
    params = header.get("params")
    if isinstance(params, dict):
        problems += [
            f"params.{key} is not an object with a value"
            for key, entry in params.items()
            if not isinstance(entry, dict) or "value" not in entry
        ]
    return problems


# --------------------------------------------------------------------------- listing
@dataclass(frozen=True)
class RunInfo:
    """One line of `station runs DIR`; `status` is one of STATUSES or "invalid".

    `folder` is the run's folder name (two copies of a run differ by it), `run_id` the id
    its header records (the folder name when the header cannot be read).
    """

    run_id: str
    path: Path
    procedure: str
    status: str
    n_steps: int
    started_utc: str
    message: str = ""
    reanalysis: dict[str, Any] | None = None

    @property
    def folder(self) -> str:
        return self.path.name

    @property
    def crashed(self) -> bool:
        return self.status == "crashed"


# Any of these marks a folder as a run (one whose run.json is gone is listed as such); a
# `full` run's parent (full.json, sub-runs) and a study folder have none of them.
_RUN_MARKS = (HEADER_FILE, CONFIG_FILE, EVENTS_FILE, STEPS_DIR)


def list_runs(directory: str | Path) -> list[RunInfo]:
    """Run folders directly under `directory`, oldest first (by start time, then folder).

    A folder with some run files but no run.json or no config.toml is listed as
    ``invalid`` with the missing file named.
    """
    base = Path(directory)
    if not base.is_dir():
        raise RunFileError(f"{base} is not a folder of runs")
    infos = []
    for entry in sorted(base.iterdir()):
        if not entry.is_dir() or not any((entry / mark).exists() for mark in _RUN_MARKS):
            continue
        missing = [name for name in (HEADER_FILE, CONFIG_FILE) if not (entry / name).is_file()]
        if missing:
            text = " and ".join(missing)
            message = (
                f"{text} {'is' if len(missing) == 1 else 'are'} missing; restore from a backup"
            )
            infos.append(RunInfo(entry.name, entry, "?", "invalid", 0, "", message))
            continue
        try:
            run = Run.open(entry)
            state = run.state()
        except RunFileError as exc:
            infos.append(RunInfo(entry.name, entry, "?", "invalid", 0, "", str(exc)))
            continue
        infos.append(
            RunInfo(
                run_id=run.run_id,
                path=entry,
                procedure=run.procedure_name,
                status=state.status,
                n_steps=run.n_steps,
                started_utc=str(run.header.get("created_utc", "")),
                message=state.message,
                reanalysis=state.reanalysis,
            )
        )
    return sorted(infos, key=lambda info: (info.started_utc, info.folder))


__all__ = [
    "CALIBRATION_FILE",
    "EventLog",
    "Run",
    "RunInfo",
    "RunState",
    "StepRecord",
    "create_index",
    "list_runs",
    "new_run_id",
    "process_identity",
    "read_events",
    "run_path",
    "parse_events",
    "run_state",
    "safe_run_name",
    "scan_events",
    "software_versions",
]
