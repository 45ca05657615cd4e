"""Read a run directory for the report, as data only.

Only fixed file names are read, and only when they resolve (through symlinks) inside the run
directory. JSON and TOML are parsed as data; npz arrays load with ``allow_pickle=False``. Nothing
from a run file is ever executed. A file that cannot be read becomes a `problems` entry shown in
the report, never a crash: the report must still come out of a half-written run.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from station.errors import RunFileError
from station.runfile import (
    CONFIG_FILE,
    EVENTS_FILE,
    HEADER_FILE,
    RESULTS_DIR,
    RESULTS_FILE,
    RunState,
    run_state,
    scan_events,
)

# ``builder(run_data, prefix, content)``: appends a section to a `sections.RunContent`.
SectionBuilder = Callable[["RunData", str, Any], None]
# ``figures(section, notes)``: the certificate summary's rows ``[label, value ± U, note]`` of a
# procedure's results section; appends one-line notes (why a U exceeds its value) to `notes`.
SummaryFigures = Callable[[dict[str, Any], list[str]], list[list[Any]]]


@dataclass(frozen=True)
class CalibrationCheck:
    """What a run that checks another run's calibration (the sky check) shows beside it.

    `calibration_run` is the calibration run its results record (a path or run id; "" when
    none); `residual_rms_arcsec` its pooled residual RMS per line (arcsec; None: not scored).
    """

    calibration_run: str
    residual_rms_arcsec: Mapping[str, float | None]


# ``check(section)``: a procedure's own reading of its results section as a `CalibrationCheck`
# (through its results dataclass); None when the section is not one it can read.
CheckReader = Callable[[dict[str, Any]], CalibrationCheck | None]


class ReportedProcedure(Protocol):
    """What the report reads from a procedure class (declared on `procedures.base.Procedure`).

    `name` keys its results section; `report_arrays` names its ``results/<name>.npz`` files
    the builder plots; `report_section(run, prefix, content)` adds its section (None: the
    section is listed under "other results"); `summary_figures(section, notes)` gives its rows
    of the certificate summary (None: none); `acceptance_limits` maps an ``[acceptance]`` key
    to the check of that section (a `signoff.LimitSpec`); `calibration_check(section)` reads a
    run of it as a check of another run's calibration (None: it checks none); `calibrates`:
    its successful runs are calibrations such a check may score.
    """

    name: str
    report_arrays: tuple[str, ...]
    report_section: SectionBuilder | None
    summary_figures: SummaryFigures | None
    acceptance_limits: Mapping[str, Any]
    calibration_check: CheckReader | None
    calibrates: bool


def calibration_runs(runs: list[RunData], procedures: Sequence[ReportedProcedure]) -> list[RunData]:
    """The runs holding a successful section of a procedure that `calibrates`."""
    names = [p.name for p in procedures if p.calibrates]
    return [r for r in runs if any(_succeeded(r.results.get(name)) for name in names)]


def _succeeded(section: Any) -> bool:
    return isinstance(section, dict) and "error" not in section


def calibration_checkers(procedures: Sequence[ReportedProcedure]) -> dict[str, CheckReader]:
    """``{results section: reader}`` of the handed-in procedures that check a calibration."""
    return {p.name: p.calibration_check for p in procedures if p.calibration_check is not None}


@dataclass
class RunData:
    """Everything the report reads from one run directory.

    `label` is the run's path relative to the report root (``"."`` for the root itself);
    `status` is read by `station.runfile.run_state` (the one reader of the run format);
    `arrays` maps a result-array name (``results/<name>.npz``) to its arrays.
    """

    run_dir: Path
    label: str
    meta: dict[str, Any]
    config: dict[str, Any]
    status: RunState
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


def _read_state(path: Path | None, problems: list[str]) -> RunState:
    """The run's state from events.jsonl through `station.runfile` (torn lines noted)."""
    if path is None:
        return run_state([])
    try:
        events, torn = scan_events(path)
    except OSError as exc:
        problems.append(f"{EVENTS_FILE}: unreadable ({exc})")
        return run_state([])
    if torn:
        problems.append(
            f"{EVENTS_FILE}: {torn} line(s) are not JSON (torn write?) and were skipped"
        )
    return run_state(events)


def _read_arrays(
    root: Path, run_dir: Path, procedures: Sequence[ReportedProcedure], problems: list[str]
) -> dict[str, dict[str, np.ndarray]]:
    arrays: dict[str, dict[str, np.ndarray]] = {}
    for stem in dict.fromkeys(s for proc in procedures for s in proc.report_arrays):
        name = f"{RESULTS_DIR}/{stem}.npz"
        path = _safe_file(root, run_dir, name, problems)
        if path is None:
            continue
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays[stem] = {key: np.asarray(npz[key]) for key in npz.files}
        except (OSError, ValueError, EOFError) as exc:
            problems.append(f"{name}: unreadable ({exc}); its plots are left out")
    return arrays


def load_run(root: Path, run_dir: Path, procedures: Sequence[ReportedProcedure]) -> RunData:
    """Read one run directory (`run_dir` at or below `root`) and the arrays of `procedures`."""
    problems: list[str] = []
    header_path = _safe_file(root, run_dir, HEADER_FILE, problems)
    meta = _read_json_object(header_path, HEADER_FILE, problems)
    config = _read_toml(_safe_file(root, run_dir, CONFIG_FILE, problems), problems)
    status = _read_state(_safe_file(root, run_dir, EVENTS_FILE, problems), problems)
    results = _read_json_object(
        _safe_file(root, run_dir, RESULTS_FILE, problems), RESULTS_FILE, problems
    )
    arrays = _read_arrays(root, run_dir, procedures, problems)
    label = run_dir.relative_to(root).as_posix() if run_dir != root else "."
    return RunData(run_dir, label, meta, config, status, results, arrays, problems)


def sub_run_dirs(root: Path) -> list[Path]:
    """Immediate sub-directories of `root` holding a run.json, sorted, never outside `root`."""
    found = []
    for child in sorted(root.iterdir()):
        if child.is_dir() and (child / HEADER_FILE).is_file() and inside(root, child):
            found.append(child)
    return found


def load_runs(run_dir: Path, procedures: Sequence[ReportedProcedure]) -> list[RunData]:
    """Every run a report on `run_dir` covers: the directory itself and/or its sub-runs.

    A parent ("full") run with its own run.json comes first, then its sub-runs.
    """
    root = Path(run_dir)
    if not root.is_dir():
        raise RunFileError(
            f"{root}: not a directory; pass a run directory written by `station run`"
        )
    children = sub_run_dirs(root)
    has_own = (root / HEADER_FILE).is_file()
    if not has_own and not children:
        raise RunFileError(
            f"{root}: no {HEADER_FILE} here or in any sub-directory; "
            "pass a run directory written by `station run`"
        )
    runs = [load_run(root, root, procedures)] if has_own else []
    runs += [load_run(root, child, procedures) for child in children]
    return runs
