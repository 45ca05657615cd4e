"""`station import`: externally recorded frames + a CSV of stage poses -> a run directory.

The frames (16-bit TIFF/PNG, FITS or ``.npy``; one frame per file, ``uint16 [rows, cols]``, the
window whose top-left sensor pixel is ``(col0, row0)``) and the poses CSV (one row per frame,
format in docs/import.md) become a run directory (docs/run-format.md) that ``station analyze``
and ``station report`` treat like a recorded one: header, resolved config, one step file per
group of consecutive rows, events, then the procedure's analysis.

Everything is checked (CSV cells, frame files, window sizes, roles, the metadata each role
needs) before the run directory is made, so a bad input never leaves a half-written run.
The other direction, a run's frames and poses CSV in this format, is `station.app.frame_export`.
"""

from __future__ import annotations

import csv
import hashlib
import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.camera_files import load_frame
from procedures.base import Procedure
from procedures.engine import analyze_into, build_header
from procedures.registry import acceptance_keys
from procedures.steps import Acquire
from station.app.runner import (
    check_params,
    config_header,
    procedure_class,
    write_report_safely,
)
from station.config import BenchConfig, load_config
from station.devices import STAGE_AXES, Roi
from station.errors import RunFileError
from station.runfile import EventLog, Run, StepRecord, process_identity, run_path

MAX_PROBLEMS_SHOWN = 20

# Step metadata: (x column, y column, type) -> meta key holding [x, y]; scalar columns as is.
META_PAIRS: dict[str, tuple[str, str, type]] = {
    "spot_offset_px": ("spot_offset_x_px", "spot_offset_y_px", float),
    "star_px": ("star_x_px", "star_y_px", float),
    "target_px": ("target_x_px", "target_y_px", float),
    "grid": ("grid_i", "grid_j", int),
    "scan": ("scan_i", "scan_j", int),
    "visit": ("visit_x_px", "visit_y_px", int),  # phase scan: the pixel of the block (px)
}
META_SCALARS: dict[str, type] = {"ring": int, "roll_deg": float, "point": int}
META_COLUMNS: tuple[str, ...] = (
    *(c for x, y, _ in META_PAIRS.values() for c in (x, y)),
    *META_SCALARS,
)
FRAME_COLUMNS: tuple[str, ...] = ("role", "label", "col0", "row0", "exposure_ms", "timestamp_s")
# the collimator's lamp monitor: its read-back intensity (any unit, > 0; only ratios are used)
COLLIMATOR_COLUMNS: tuple[str, ...] = ("intensity",)
COLUMNS: tuple[str, ...] = ("file", *STAGE_AXES, *FRAME_COLUMNS, *META_COLUMNS, *COLLIMATOR_COLUMNS)


@dataclass(frozen=True)
class FrameRow:
    """One CSV row: a frame file and where it was taken. Pose in mm / deg; `meta` has no role."""

    line: int
    file: str
    path: Path
    pose: dict[str, float]
    role: str
    label: str
    col0: int
    row0: int
    exposure_ms: float | None
    timestamp_s: float | None
    meta: dict[str, Any]
    intensity: float | None = None


@dataclass
class StepGroup:
    """Consecutive rows that form one step (a frame stack sharing pose, window and metadata)."""

    label: str
    role: str
    pose: dict[str, float]
    meta: dict[str, Any]
    rows: list[FrameRow] = field(default_factory=list)

    @property
    def lines(self) -> str:
        first, last = self.rows[0].line, self.rows[-1].line
        return f"line {first}" if first == last else f"lines {first}-{last}"


@dataclass(frozen=True)
class ImportOutcome:
    """What `import_run` made; `analysis_error` is None when the analysis succeeded."""

    run_dir: Path
    n_steps: int
    n_frames: int
    analysis_error: str | None = None


class _Problem(ValueError):
    """One bad cell (message without the file/line prefix)."""


# --------------------------------------------------------------------------- the CSV
def read_poses(poses_csv: str | Path, frames_dir: str | Path) -> list[FrameRow]:
    """Parse the poses CSV; every frame file must exist inside `frames_dir`.

    All bad rows are reported together in one `RunFileError` naming the file and lines.
    """
    poses_csv, frames_dir = Path(poses_csv), Path(frames_dir)
    if not poses_csv.is_file():
        raise RunFileError(f"poses file {poses_csv} not found: give the CSV of stage poses")
    if not frames_dir.is_dir():
        raise RunFileError(f"frames folder {frames_dir} not found: give the folder of the frames")
    with poses_csv.open(newline="", encoding="utf-8-sig") as stream:
        reader = csv.DictReader(stream)
        header = _check_header(poses_csv, reader.fieldnames)
        reader.fieldnames = header
        rows, problems = [], []
        for cells in reader:
            try:
                rows.append(_parse_row(cells, reader.line_num, frames_dir.resolve()))
            except _Problem as exc:
                problems.append(f"line {reader.line_num}: {exc}")
    if problems:
        shown = "\n".join(f"  - {p}" for p in problems[:MAX_PROBLEMS_SHOWN])
        more = len(problems) - MAX_PROBLEMS_SHOWN
        tail = f"\n  ... and {more} more" if more > 0 else ""
        raise RunFileError(
            f"poses file {poses_csv}: {len(problems)} bad row(s):\n{shown}{tail}\n"
            "Fix these cells (see docs/import.md) and import again."
        )
    if not rows:
        raise RunFileError(f"poses file {poses_csv} lists no frames (only a header line)")
    return rows


def _check_header(poses_csv: Path, fieldnames) -> list[str]:
    header = [name.strip() for name in fieldnames or []]
    where = f"poses file {poses_csv} line 1"
    if not header:
        raise RunFileError(f"{where}: empty; the first line must name the columns")
    duplicated = sorted({c for c in header if header.count(c) > 1})
    unknown = [c for c in header if c not in COLUMNS]
    if "file" not in header or duplicated or unknown:
        raise RunFileError(
            f"{where}: bad header (missing 'file': {'file' not in header}, unknown columns "
            f"{unknown}, repeated {duplicated}); known columns: {', '.join(COLUMNS)}"
        )
    return header


def _parse_row(cells: Mapping[str, str | None], line: int, frames_dir: Path) -> FrameRow:
    if None in cells:
        raise _Problem("more cells than header columns")

    def text(column: str) -> str:
        value = cells.get(column)
        return "" if value is None else value.strip()

    name = text("file")
    if not name:
        raise _Problem("column file: empty file name")
    path = (frames_dir / name).resolve()
    if not path.is_relative_to(frames_dir):
        raise _Problem(f"column file: {name!r} lies outside the frames folder {frames_dir}")
    if not path.is_file():
        raise _Problem(f"column file: frame file {path} not found")
    pose = {axis: _float(text(axis), axis) if text(axis) else 0.0 for axis in STAGE_AXES}
    exposure_ms = _float(text("exposure_ms"), "exposure_ms") if text("exposure_ms") else None
    if exposure_ms is not None and not exposure_ms > 0:
        raise _Problem(f"column exposure_ms: must be > 0, got {exposure_ms}")
    timestamp_s = _float(text("timestamp_s"), "timestamp_s") if text("timestamp_s") else None
    intensity = _float(text("intensity"), "intensity") if text("intensity") else None
    if intensity is not None and not intensity > 0:
        raise _Problem(f"column intensity: must be > 0 (the lamp monitor), got {intensity}")
    col0, row0 = (_int(text(c) or "0", c, minimum=0) for c in ("col0", "row0"))
    meta: dict[str, Any] = {}
    for key, (x_col, y_col, kind) in META_PAIRS.items():
        given = [bool(text(x_col)), bool(text(y_col))]
        if any(given) and not all(given):
            raise _Problem(f"columns {x_col}, {y_col}: give both or neither")
        if all(given):
            meta[key] = [_typed(text(c), c, kind) for c in (x_col, y_col)]
    for key, kind in META_SCALARS.items():
        if text(key):
            meta[key] = _typed(text(key), key, kind)
    if "visit" in meta and "scan" not in meta:
        raise _Problem(
            "columns visit_x_px, visit_y_px: a phase-scan visit needs its node in scan_i, "
            "scan_j too (give all four or none)"
        )
    return FrameRow(
        line=line,
        file=name,
        path=path,
        pose=pose,
        role=text("role"),
        label=text("label"),
        col0=col0,
        row0=row0,
        exposure_ms=exposure_ms,
        timestamp_s=timestamp_s,
        meta=meta,
        intensity=intensity,
    )


def _typed(text: str, column: str, kind: type) -> float | int:
    return _int(text, column) if kind is int else _float(text, column)


def _float(text: str, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _Problem(f"column {column}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise _Problem(f"column {column}: {text!r} is not finite")
    return value


def _int(text: str, column: str, minimum: int | None = None) -> int:
    try:
        value = int(text)
    except ValueError:
        raise _Problem(f"column {column}: {text!r} is not an integer") from None
    if minimum is not None and value < minimum:
        raise _Problem(f"column {column}: {value} is below {minimum} (a pixel index)")
    return value


# --------------------------------------------------------------------------- steps
def group_steps(rows: list[FrameRow], poses_csv: str | Path = "poses.csv") -> list[StepGroup]:
    """Consecutive rows with the same label (without a label: same pose, role and metadata)
    form one step. Rows of one step must agree on pose, role, metadata, window and exposure."""
    groups: list[StepGroup] = []
    role_counts: dict[str, int] = {}
    for row in rows:
        last = groups[-1] if groups else None
        if last is not None and _same_step(last, row):
            _check_member(last, row, poses_csv)
            last.rows.append(row)
            continue
        label = row.label or f"{row.role or 'step'} {role_counts.get(row.role, 0)}"
        role_counts[row.role] = role_counts.get(row.role, 0) + 1
        groups.append(StepGroup(label, row.role, dict(row.pose), dict(row.meta), [row]))
    return groups


def _same_step(group: StepGroup, row: FrameRow) -> bool:
    first = group.rows[0]
    if first.label or row.label:
        return first.label == row.label
    return (row.pose, row.role, row.meta) == (group.pose, group.role, group.meta)


def _check_member(group: StepGroup, row: FrameRow, poses_csv: str | Path) -> None:
    first = group.rows[0]
    differing = [k for k in {**first.meta, **row.meta} if row.meta.get(k) != first.meta.get(k)]
    columns = ", ".join(c for key in differing for c in _columns_of(key))
    for what, mine, theirs in (
        ("pose", row.pose, first.pose),
        ("role", row.role, first.role),
        (
            f"step metadata (columns {columns})",
            {k: row.meta.get(k) for k in differing},
            {k: first.meta.get(k) for k in differing},
        ),
        ("window origin (col0, row0)", (row.col0, row.row0), (first.col0, first.row0)),
        ("exposure_ms", row.exposure_ms, first.exposure_ms),
        ("intensity", row.intensity, first.intensity),
    ):
        if mine != theirs:
            raise RunFileError(
                f"poses file {poses_csv} line {row.line}: {what} {mine} differs from {theirs} "
                f"of the step {group.label!r} started at line {first.line}; the frames of one "
                "step share pose, role, metadata, window, exposure and lamp intensity (give "
                "them another label)"
            )


def check_roles(groups: list[StepGroup], cls: type[Procedure], poses_csv: str | Path) -> None:
    """Every step's role is one `cls`'s analysis knows (`cls.roles`), with the metadata that
    role needs. A procedure that declares no roles keeps any role."""
    known = cls.roles
    for group in groups:
        where = f"poses file {poses_csv} {group.lines} (step {group.label!r})"
        if known is None:
            continue  # an operator's procedure that declares no roles: any role is kept
        if group.role not in known:
            raise RunFileError(
                f"{where}: role {group.role!r} is not one the {cls.name} analysis knows; "
                f"use one of {', '.join(known)} (column role)"
            )
        missing = [key for key in known[group.role] if key not in group.meta]
        if missing:
            columns = [c for key in missing for c in _columns_of(key)]
            raise RunFileError(
                f"{where}: role {group.role!r} needs the columns {', '.join(columns)}"
            )


def check_phase_scan(groups: list[StepGroup], poses_csv: str | Path) -> None:
    """The scan steps are all phase-scan visits (node and visit given) or none is: the
    S-curve analysis reads a phase scan from the visits."""
    scan = [g for g in groups if g.role == "scan"]
    with_visit = [g for g in scan if "visit" in g.meta]
    if not with_visit or len(with_visit) == len(scan):
        return
    odd = next(g for g in scan if "visit" not in g.meta)
    example = with_visit[0]
    raise RunFileError(
        f"poses file {poses_csv} {odd.lines} (step {odd.label!r}): a scan step without "
        f"visit_x_px, visit_y_px, but the step {example.label!r} ({example.lines}) has them; "
        "a phase scan gives scan_i, scan_j, visit_x_px, visit_y_px on every scan row, a grid "
        "scan gives no visit"
    )


def _columns_of(key: str) -> tuple[str, ...]:
    return META_PAIRS[key][:2] if key in META_PAIRS else (key,)


def load_step_frames(group: StepGroup, config: BenchConfig, poses_csv: str | Path):
    """The frames of one step, ``uint16 [n, rows, cols]``, and their `Roi` on the sensor."""
    frames = []
    for row in group.rows:
        where = f"poses file {poses_csv} line {row.line}"
        try:
            frame = load_frame(row.path)
        except RunFileError as exc:
            raise RunFileError(f"{where}: {exc}") from None
        if frames and frame.shape != frames[0].shape:
            raise RunFileError(
                f"{where}: frame {row.file} is {frame.shape[1]}x{frame.shape[0]} px, the step "
                f"{group.label!r} started at line {group.rows[0].line} with "
                f"{frames[0].shape[1]}x{frames[0].shape[0]} px; the frames of a step share "
                "one window size"
            )
        frames.append(frame)
    stack = np.stack(frames)
    first = group.rows[0]
    roi = Roi(first.col0, first.row0, stack.shape[2], stack.shape[1])
    sensor = config.sensor
    if roi.col0 + roi.width > sensor.width_px or roi.row0 + roi.height > sensor.height_px:
        raise RunFileError(
            f"poses file {poses_csv} {group.lines}: window {roi.width}x{roi.height} px at "
            f"({roi.col0}, {roi.row0}) extends past the {sensor.width_px}x{sensor.height_px} "
            "px sensor of the config; check col0/row0 and sensor.width_px/height_px"
        )
    full_scale = 2**sensor.bit_depth - 1
    if int(stack.max()) > full_scale:
        raise RunFileError(
            f"poses file {poses_csv} {group.lines}: counts up to {int(stack.max())} exceed the "
            f"{sensor.bit_depth}-bit range of the config (sensor.bit_depth); if the camera "
            "left-justifies its samples, shift them back before importing"
        )
    return stack, roi


# --------------------------------------------------------------------------- the run
def import_run(
    frames_dir: str | Path,
    poses_csv: str | Path,
    config_path: str | Path,
    out: str | Path,
    procedure: str,
    values: Mapping[str, Any] | None = None,
    *,
    report: bool = True,
) -> ImportOutcome:
    """Make run directory `out` from recorded frames and their poses, then analyse it.

    `procedure` is a built-in name (or an operator's FILE.py); `values` its parameters,
    validated by the procedure's `Param`s. `out` may not leave its parent folder. Bad input
    raises before anything is written; a failed analysis is returned in `analysis_error`
    (stored in results.json as for a recorded run; rerun with `station analyze`).
    """
    frames_dir, poses_csv, config_path = Path(frames_dir), Path(poses_csv), Path(config_path)
    cls = procedure_class(procedure)
    proc = cls(**dict(values or {}))  # a run directory parameter is resolved (`Param.run_of`)
    check_params(proc)  # the files the parameters name, e.g. that reference.run is a reference
    config = load_config(config_path, acceptance_keys=acceptance_keys(cls))
    out = Path(out)
    run_dir = run_path(out.parent, out.name)
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise RunFileError(f"{run_dir} exists and is not an empty folder; choose another --out")
    groups = group_steps(read_poses(poses_csv, frames_dir), poses_csv)
    check_roles(groups, cls, poses_csv)
    check_phase_scan(groups, poses_csv)
    for group in groups:  # every frame checked before anything is written
        load_step_frames(group, config, poses_csv)

    config_text = config.to_toml()
    lamp_monitor = any(g.rows[0].intensity is not None for g in groups)
    bench = _describe_source(config, frames_dir, poses_csv, lamp_monitor)
    imported_from = {
        "frames_dir": str(frames_dir.resolve()),
        "poses_csv": str(poses_csv.resolve()),
        "poses_sha256": hashlib.sha256(poses_csv.read_bytes()).hexdigest(),
        "config_path": str(config_path.resolve()),
    }
    n_frames = sum(len(g.rows) for g in groups)
    source = ("imported_from", imported_from)
    with importing_run(
        run_dir, proc, bench, config, config_text, source, len(groups), "import"
    ) as (run, log):
        for index, group in enumerate(groups, start=1):
            frames, roi = load_step_frames(group, config, poses_csv)
            record = _record(index, group, frames, roi, config)
            log.append("step", index=index, label=group.label, pose=group.pose, frames=len(frames))
            path = run.write_step(record)
            log.append("checkpoint", index=index, file=f"steps/{path.name}")
        error = finish_import(run, proc, log, f"{len(groups)} steps imported")
    if report:
        write_report_safely(run_dir, cls)
    return ImportOutcome(run_dir, len(groups), n_frames, error)


def _describe_source(
    config: BenchConfig, frames_dir: Path, poses_csv: Path, lamp_monitor: bool
) -> dict[str, Any]:
    """The header's `bench`: where the data came from (no devices were driven)."""
    lamp = (
        f"lamp intensity recorded ({poses_csv.name}, column intensity)"
        if lamp_monitor
        else "not recorded"
    )
    return imported_bench(
        config,
        stage=f"recorded poses ({poses_csv.name})",
        collimator=lamp + "; shutter state implied by the role",
        camera=f"recorded frames ({frames_dir.name})",
    )


def imported_bench(config: BenchConfig, *, stage: str, collimator: str, camera: str) -> dict:
    """The header's `bench` of a run made from recorded files: what stood for each device (no
    device was driven)."""
    return {
        "simulated": False,
        "mount": config.bench.mount,
        "imported": True,
        "stage": stage,
        "collimator": collimator,
        "camera": camera,
    }


@contextmanager
def importing_run(
    run_dir: Path,
    proc: Procedure,
    bench: dict[str, Any],
    config: BenchConfig,
    config_text: str,
    source: tuple[str, dict[str, Any]],
    n_steps: int,
    what: str,
) -> Iterator[tuple[Run, EventLog]]:
    """Create run `run_dir` of recorded data (its config.toml `config_text`) and hold its writer
    lock and event log open for the block that writes its steps, then calls `finish_import`.

    `source` is ``(header key, where the data came from)``; the ``start`` event records it as
    `imported_from`. An exception from the block (a frame changed since the check, a full disk)
    is logged as a failed stop (``{what} stopped: ...``) and raised again.
    """
    key, origin = source
    header = build_header(
        proc, bench, run_dir.name, config_text, {**config_header(config), key: origin}
    )
    run = Run.create(run_dir, header, config_text)
    with run.writer_lock(), run.open_event_log() as log:
        log.append("start", **process_identity(), resume=False, first_step=1, bench=bench,
                   planned_steps=n_steps, estimated_s=0.0, imported_from=origin)  # fmt: skip
        try:
            yield run, log
        except Exception as exc:
            message = f"{what} stopped: {type(exc).__name__}: {exc}"
            log.append("stop", status="failed", message=message, device=None)
            raise


def finish_import(run: Run, proc: Procedure, log: EventLog, summary: str) -> str | None:
    """Analyse the imported run into results.json and log its successful stop (`summary`, then
    whether the analysis was written); the analysis error, or None."""
    error = analyze_into(run, proc, log, reraise=False)
    message = summary + (f"; analysis failed: {error}" if error else "; analysis written")
    log.append("stop", status="success", message=message, device=None)
    return error


def _record(
    index: int, group: StepGroup, frames: np.ndarray, roi: Roi, config: BenchConfig
) -> StepRecord:
    first = group.rows[0]
    exposure_ms = first.exposure_ms if first.exposure_ms is not None else config.camera.exposure_ms
    timestamps_s = np.array(
        [np.nan if r.timestamp_s is None else r.timestamp_s for r in group.rows], dtype=np.float64
    )
    known = timestamps_s[np.isfinite(timestamps_s)]
    shutter_open = group.role != "dark"
    meta = {"role": group.role, **group.meta} if group.role else dict(group.meta)
    request = Acquire(
        group.label,
        pose=group.pose,
        frames=len(frames),
        shutter_open=shutter_open,
        roi=roi,
        exposure_ms=exposure_ms,
        meta=meta,
    ).to_json()
    record = StepRecord(
        index=index,
        label=group.label,
        meta=meta,
        pose_commanded=dict(group.pose),
        pose_readback=dict(group.pose),
        frames=frames,
        timestamps_s=timestamps_s,
        roi=roi,
        collimator={
            "shutter_open": shutter_open,
            **({} if first.intensity is None else {"intensity": first.intensity}),
        },
        exposure_ms=float(exposure_ms),
        t_start_s=float(known.min()) if known.size else math.nan,
        t_end_s=float(known.max()) if known.size else math.nan,
        request={**request, "imported": True},
        camera_meta={
            "source": "import",
            "files": [r.file for r in group.rows],
            "lines": [r.line for r in group.rows],
            "exposure_from": "csv" if first.exposure_ms is not None else "config",
        },
    )
    return record.normalised()


__all__ = [
    "FrameRow",
    "ImportOutcome",
    "StepGroup",
    "check_phase_scan",
    "check_roles",
    "group_steps",
    "import_run",
    "load_step_frames",
    "read_poses",
]
