"""A run's frames (one file per frame) and its poses CSV in the import format of docs/import.md.

The inverse of `station.app.importer`: ``station import`` of the exported folder gives a run
with the same steps (frames byte for byte, read-back poses, metadata) and so the same results.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from station.app.importer import (
    COLLIMATOR_COLUMNS,
    FRAME_COLUMNS,
    META_COLUMNS,
    META_PAIRS,
    META_SCALARS,
)
from station.devices import STAGE_AXES
from station.errors import RunFileError
from station.runfile import Run, StepRecord

POSES_FILE = "poses.csv"
FRAME_FORMATS: dict[str, str] = {"npy": ".npy", "tiff": ".tif", "fits": ".fits"}


def export_run_frames(
    run_dir: str | Path,
    out_dir: str | Path,
    *,
    file_format: str | Callable[[StepRecord], str] = "npy",
) -> Path:
    """Write a run's frames (one file per frame) and ``poses.csv`` in the import format.

    `file_format` is ``"npy"``, ``"tiff"`` or ``"fits"``, or a function of the step record
    returning one of them. The run's config.toml is copied beside. Returns the CSV path.
    Poses are the read-back poses; floats are written with full precision (exact round trip).
    """
    run = Run.open(run_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / POSES_FILE
    if csv_path.exists():
        raise RunFileError(f"{csv_path} exists; export into an empty folder")
    rows: list[dict[str, str]] = []
    used: set[str] = set()
    previous_label = None
    for record in run.steps():
        if record.label == previous_label:
            raise RunFileError(
                f"{run.path}: steps {record.index - 1} and {record.index} share the label "
                f"{record.label!r}; an import would merge them into one step"
            )
        previous_label = record.label
        fmt = file_format(record) if callable(file_format) else file_format
        if fmt not in FRAME_FORMATS:
            raise ValueError(f"file_format {fmt!r}: use one of {sorted(FRAME_FORMATS)}")
        meta_cells = _meta_cells(record)
        intensity = record.collimator.get("intensity")
        if isinstance(intensity, int | float) and not isinstance(intensity, bool):
            meta_cells["intensity"] = repr(float(intensity))
        used.update(meta_cells)
        for k, frame in enumerate(record.frames):
            name = f"step{record.index:06d}_f{k:03d}{FRAME_FORMATS[fmt]}"
            _write_frame(out_dir / name, frame, fmt)
            rows.append(
                {
                    "file": name,
                    **{a: repr(float(record.pose_readback.get(a, 0.0))) for a in STAGE_AXES},
                    "role": str(record.meta.get("role", "")),
                    "label": record.label,
                    "col0": str(record.roi.col0),
                    "row0": str(record.roi.row0),
                    "exposure_ms": repr(float(record.exposure_ms)),
                    "timestamp_s": repr(float(record.timestamps_s[k])),
                    **meta_cells,
                }
            )
    optional = (*META_COLUMNS, *COLLIMATOR_COLUMNS)
    columns = ["file", *STAGE_AXES, *FRAME_COLUMNS, *(c for c in optional if c in used)]
    with csv_path.open("w", newline="", encoding="utf-8") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    (out_dir / "config.toml").write_text(run.config_text(), encoding="utf-8")
    return csv_path


def _meta_cells(record: StepRecord) -> dict[str, str]:
    cells = {}
    for key, value in record.meta.items():
        if key == "role":
            continue
        if key in META_PAIRS:
            x_col, y_col, kind = META_PAIRS[key]
            cells[x_col], cells[y_col] = (_cell(v, kind) for v in value)
        elif key in META_SCALARS:
            cells[key] = _cell(value, META_SCALARS[key])
        else:
            raise RunFileError(
                f"{record.label!r} (step {record.index}): metadata {key!r} has no import "
                f"column; the import format carries {', '.join(META_COLUMNS)}"
            )
    return cells


def _cell(value: Any, kind: type) -> str:
    return str(int(value)) if kind is int else repr(float(value))


def _write_frame(path: Path, frame: np.ndarray, fmt: str) -> None:
    if fmt == "npy":
        np.save(path, frame)
    elif fmt == "tiff":
        if not cv2.imwrite(str(path), frame):
            raise RunFileError(f"OpenCV could not write {path}")
    else:
        from astropy.io import fits

        fits.PrimaryHDU(frame).writeto(path)


__all__ = ["FRAME_FORMATS", "POSES_FILE", "export_run_frames"]
