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
import json
import os
import platform
import re
import secrets
import socket
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from station.devices import Roi
from station.errors import RunFileError
from station.files import (
    atomic_write_npz,
    atomic_write_text,
    dumps,
    is_tmp_name,
    json_normalise,
    last_byte,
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
        """Everything but the arrays, JSON-ready."""
        return {
            "index": self.index,
            "label": self.label,
            "meta": self.meta,
            "pose_commanded": self.pose_commanded,
            "pose_readback": self.pose_readback,
            "roi": [self.roi.col0, self.roi.row0, self.roi.width, self.roi.height],
            "collimator": self.collimator,
            "exposure_ms": self.exposure_ms,
            "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s,
            "request": self.request,
            "camera_meta": self.camera_meta,
        }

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
        self._file.close()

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
    events, torn = [], 0
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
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


# --------------------------------------------------------------------------- the run
class Run:
    """A run directory. Make with `Run.create` (new) or `Run.open` (existing)."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.path = path
        self.header = header

    # ---- construction
    @classmethod
    def create(cls, path: str | Path, header: Mapping[str, Any], config_text: str = "") -> Run:
        """Make a new run directory with its header and config; refuses an existing run."""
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
        atomic_write_text(path / CONFIG_FILE, config_text)
        atomic_write_text(path / HEADER_FILE, dumps(full, indent=2) + "\n")
        return cls(path, full)

    @classmethod
    def open(cls, path: str | Path) -> Run:
        """Open an existing run directory (reads the header only)."""
        path = Path(path)
        header_path = path / HEADER_FILE
        if not header_path.is_file():
            raise RunFileError(f"{path} is not a run directory (no {HEADER_FILE}); check the path")
        try:
            header = json.loads(header_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RunFileError(
                f"{header_path} is not valid JSON ({exc}); the run is damaged"
            ) from exc
        if not isinstance(header, dict) or header.get("format") != RUN_FORMAT:
            raise RunFileError(f"{header_path} is not a run header of this station")
        if int(header.get("format_version", 0)) > RUN_FORMAT_VERSION:
            raise RunFileError(
                f"{path} uses run format {header['format_version']}, newer than this station "
                f"reads ({RUN_FORMAT_VERSION}); update the station software"
            )
        return cls(path, header)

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
        path = self.path / CONFIG_FILE
        return path.read_text(encoding="utf-8") if path.exists() else ""

    @property
    def steps_dir(self) -> Path:
        return self.path / STEPS_DIR

    @property
    def devices_dir(self) -> Path:
        return self.path / DEVICES_DIR

    @property
    def results_dir(self) -> Path:
        return self.path / RESULTS_DIR

    @property
    def report_dir(self) -> Path:
        return self.path / REPORT_DIR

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
        """Number of stored steps: the unbroken run of step files 1, 2, ... ."""
        n = 0
        for index in self._stored_indices():
            if index != n + 1:
                break
            n = index
        return n

    def step(self, index: int) -> StepRecord:
        """Stored step `index` (1-based)."""
        path = self.step_path(index)
        if not path.is_file():
            raise RunFileError(f"{self.path}: step {index} is not stored ({path.name} missing)")
        try:
            with np.load(path, allow_pickle=False) as data:
                info = json.loads(str(data["info"]))
                frames = data["frames"]
                timestamps_s = data["timestamps_s"]
        except (OSError, ValueError, KeyError) as exc:
            raise RunFileError(f"{path} is unreadable ({exc}); the step file is damaged") from exc
        return StepRecord.from_info(info, frames, timestamps_s)

    def steps(self) -> Iterator[StepRecord]:
        """Stored steps in order, loaded one at a time."""
        for index in range(1, self.n_steps + 1):
            yield self.step(index)

    def write_step(self, record: StepRecord) -> Path:
        """Store `record` atomically as ``steps/NNNNNN.npz``; return the path."""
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
        """Remove temp files and step files past the unbroken prefix (before a resume)."""
        removed = []
        n = self.n_steps
        for folder in (self.path, self.steps_dir, self.results_dir):
            if not folder.is_dir():
                continue
            for entry in folder.iterdir():
                is_tmp = is_tmp_name(entry.name)
                match = _STEP_NAME.match(entry.name) if folder == self.steps_dir else None
                if is_tmp or (match and int(match.group(1)) > n):
                    entry.unlink()
                    removed.append(entry)
        return removed

    # ---- events and status
    @property
    def events_path(self) -> Path:
        return self.path / EVENTS_FILE

    def events(self) -> list[dict[str, Any]]:
        return read_events(self.events_path)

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
    @property
    def results_path(self) -> Path:
        return self.path / RESULTS_FILE

    def read_results(self) -> dict[str, Any]:
        if not self.results_path.exists():
            return {}
        try:
            return json.loads(self.results_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise RunFileError(
                f"{self.results_path} is not valid JSON ({exc}); rerun analysis"
            ) from exc

    def write_results(self, name: str, section: Mapping[str, Any]) -> None:
        """Set ``results.json[name] = section`` (atomic rewrite of the whole file)."""
        results = self.read_results()
        results[name] = json_normalise(dict(section))
        atomic_write_text(self.results_path, dumps(results, indent=2) + "\n")

    def save_array(self, name: str, **arrays: np.ndarray) -> Path:
        """Store result arrays as ``results/<name>.npz`` (atomic); numeric arrays only."""
        if not _ARRAY_NAME.match(name):
            raise RunFileError(f"result array name {name!r}: use letters, digits, '.', '_', '-'")
        self.results_dir.mkdir(exist_ok=True)
        clean = {key: np.asarray(value) for key, value in arrays.items()}
        for key, value in clean.items():
            if value.dtype == object:
                raise RunFileError(f"result array {name}.{key} has dtype object; runs hold data")
        path = self.results_dir / f"{name}.npz"
        atomic_write_npz(path, clean)
        return path

    def load_array(self, name: str) -> dict[str, np.ndarray]:
        path = self.results_dir / f"{name}.npz"
        if not path.is_file():
            raise RunFileError(f"{self.path}: no result arrays {name!r}; run `station analyze`")
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}


# --------------------------------------------------------------------------- listing
@dataclass(frozen=True)
class RunInfo:
    """One line of `station runs DIR`; `status` is one of STATUSES or "invalid"."""

    run_id: str
    path: Path
    procedure: str
    status: str
    n_steps: int
    started_utc: str
    message: str = ""
    reanalysis: dict[str, Any] | None = None

    @property
    def crashed(self) -> bool:
        return self.status == "crashed"


def list_runs(directory: str | Path) -> list[RunInfo]:
    """Run directories directly under `directory`, oldest first (by start time, then name)."""
    base = Path(directory)
    if not base.is_dir():
        raise RunFileError(f"{base} is not a folder of runs")
    infos = []
    for entry in sorted(base.iterdir()):
        if not (entry / HEADER_FILE).is_file():
            continue
        try:
            run = Run.open(entry)
        except RunFileError as exc:
            infos.append(RunInfo(entry.name, entry, "?", "invalid", 0, "", str(exc)))
            continue
        state = run.state()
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
    return sorted(infos, key=lambda info: (info.started_utc, info.run_id))


__all__ = [
    "EventLog",
    "Run",
    "RunInfo",
    "RunState",
    "StepRecord",
    "list_runs",
    "new_run_id",
    "process_identity",
    "read_events",
    "run_path",
    "run_state",
    "safe_run_name",
    "scan_events",
    "software_versions",
]
