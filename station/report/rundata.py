"""Read a run directory for the report, as data only.

Only fixed file names are read, and only when they resolve (through symlinks) inside the run
directory. JSON and TOML are parsed as data; npz arrays load with ``allow_pickle=False``. Nothing
from a run file is ever executed. A file that cannot be read becomes a `problems` entry shown in
the report, never a crash: the report must still come out of a half-written run.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from station.errors import RunFileError

RUN_FILE = "run.json"
CONFIG_FILE = "config.toml"
EVENTS_FILE = "events.jsonl"
RESULTS_FILE = "results.json"
ARRAY_FILES = {
    "reference-psf": "results/reference_epsf.npz",
    "scurve": "results/scurve.npz",
    "distortion": "results/distortion.npz",
}
FINAL_STATUSES = ("success", "aborted", "failed")


@dataclass(frozen=True)
class RunStatus:
    """How a run ended: ``success | aborted | failed``, or ``incomplete`` with no stop event."""

    status: str
    message: str = ""
    modelled_s: float | None = None  # modelled lab duration of the whole plan (first start event)
    wall_elapsed_s: float | None = None  # wall-clock time of the acquisitions, over resumes


@dataclass
class RunData:
    """Everything the report reads from one run directory.

    `label` is the run's path relative to the report root (``"."`` for the root itself);
    `arrays` maps a procedure name to the arrays of its npz file.
    """

    run_dir: Path
    label: str
    meta: dict[str, Any]
    config: dict[str, Any]
    status: RunStatus
    results: dict[str, Any]
    arrays: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def title(self) -> str:
        """Run id if known, else the label."""
        run_id = self.meta.get("run_id")
        return str(run_id) if run_id not in (None, "") else self.label

    @property
    def procedure(self) -> str:
        """Procedure name: run.json holds a name or ``{"name", "class", "title"}``."""
        procedure = self.meta.get("procedure")
        if isinstance(procedure, dict):
            procedure = procedure.get("name")
        return str(procedure) if procedure not in (None, "") else ""


def error_text(error: Any) -> str:
    """One line for a section's ``"error"``: a message, or ``{"type", "message", ...}``."""
    if isinstance(error, dict):
        kind, message = error.get("type"), error.get("message")
        return f"{kind}: {message}" if kind else str(message)
    return str(error)


def error_traceback(error: Any) -> str:
    """The traceback stored with an error, if any."""
    trace = error.get("traceback") if isinstance(error, dict) else None
    return trace if isinstance(trace, str) else ""


def inside(root: Path, path: Path) -> bool:
    """True when `path` resolves (symlinks followed) to `root` or below it."""
    try:
        path.resolve().relative_to(root.resolve())
    except ValueError:
        return False
    return True


def _safe_file(root: Path, run_dir: Path, name: str, problems: list[str]) -> Path | None:
    path = run_dir / name
    if not path.exists():
        return None
    if not inside(root, path):
        problems.append(f"{name}: refused, it points outside the run directory")
        return None
    if not path.is_file():
        problems.append(f"{name}: not a regular file")
        return None
    return path


def _read_json_object(path: Path | None, name: str, problems: list[str]) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        problems.append(f"{name}: unreadable ({exc}); re-run `station analyze` to rewrite it")
        return {}
    if not isinstance(data, dict):
        problems.append(f"{name}: expected a JSON object, found {type(data).__name__}")
        return {}
    return data


def _read_toml(path: Path | None, problems: list[str]) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        problems.append(f"{CONFIG_FILE}: unreadable ({exc}); acceptance limits cannot be applied")
        return {}


def read_status(path: Path | None, problems: list[str]) -> RunStatus:
    """Status from the last ``{"event": "stop"}`` line of events.jsonl."""
    if path is None:
        return RunStatus("incomplete", "no events.jsonl: the run never started or was not saved")
    stop: dict[str, Any] | None = None
    bad_lines = 0
    modelled_s: float | None = None
    wall_s: float | None = None
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        problems.append(f"{EVENTS_FILE}: unreadable ({exc})")
        return RunStatus("incomplete", "events.jsonl could not be read")
    for line in lines:
        if not line.strip():
            continue
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            bad_lines += 1
            continue
        if not isinstance(event, dict):
            continue
        if event.get("event") == "start" and modelled_s is None:
            if isinstance(event.get("estimated_s"), int | float):
                modelled_s = float(event["estimated_s"])
        if event.get("event") == "stop":
            stop = event
            if isinstance(event.get("wall_elapsed_s"), int | float):
                wall_s = (wall_s or 0.0) + float(event["wall_elapsed_s"])
    if bad_lines:
        problems.append(
            f"{EVENTS_FILE}: {bad_lines} line(s) are not JSON (torn write?) and were skipped"
        )
    if stop is None:
        return RunStatus("incomplete", "no stop event: the run is still going or was killed")
    status = str(stop.get("status", "unknown"))
    message = stop.get("message") or stop.get("error") or stop.get("reason") or ""
    return RunStatus(status, str(message), modelled_s, wall_s)


def _read_arrays(
    root: Path, run_dir: Path, problems: list[str]
) -> dict[str, dict[str, np.ndarray]]:
    arrays: dict[str, dict[str, np.ndarray]] = {}
    for procedure, name in ARRAY_FILES.items():
        path = _safe_file(root, run_dir, name, problems)
        if path is None:
            continue
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays[procedure] = {key: np.asarray(npz[key]) for key in npz.files}
        except (OSError, ValueError, EOFError) as exc:
            problems.append(f"{name}: unreadable ({exc}); its plots are left out")
    return arrays


def load_run(root: Path, run_dir: Path) -> RunData:
    """Read one run directory (`run_dir` at or below `root`)."""
    problems: list[str] = []
    meta = _read_json_object(_safe_file(root, run_dir, RUN_FILE, problems), RUN_FILE, problems)
    config = _read_toml(_safe_file(root, run_dir, CONFIG_FILE, problems), problems)
    status = read_status(_safe_file(root, run_dir, EVENTS_FILE, problems), problems)
    results = _read_json_object(
        _safe_file(root, run_dir, RESULTS_FILE, problems), RESULTS_FILE, problems
    )
    arrays = _read_arrays(root, run_dir, problems)
    label = run_dir.relative_to(root).as_posix() if run_dir != root else "."
    return RunData(run_dir, label, meta, config, status, results, arrays, problems)


def sub_run_dirs(root: Path) -> list[Path]:
    """Immediate sub-directories of `root` holding a run.json, sorted, never outside `root`."""
    found = []
    for child in sorted(root.iterdir()):
        if child.is_dir() and (child / RUN_FILE).is_file() and inside(root, child):
            found.append(child)
    return found


def load_runs(run_dir: Path) -> list[RunData]:
    """Every run a report on `run_dir` covers: the directory itself and/or its sub-runs.

    A parent ("full") run with its own run.json comes first, then its sub-runs.
    """
    root = Path(run_dir)
    if not root.is_dir():
        raise RunFileError(
            f"{root}: not a directory; pass a run directory written by `station run`"
        )
    children = sub_run_dirs(root)
    has_own = (root / RUN_FILE).is_file()
    if not has_own and not children:
        raise RunFileError(
            f"{root}: no {RUN_FILE} here or in any sub-directory; "
            "pass a run directory written by `station run`"
        )
    runs = [load_run(root, root)] if has_own else []
    runs += [load_run(root, child) for child in children]
    return runs
