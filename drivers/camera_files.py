"""Replay of recorded frames: a directory of 16-bit images plus a manifest of stage poses.

Frame files: 16-bit mono TIFF/PNG (read with ``cv2.imread(..., cv2.IMREAD_UNCHANGED)``), FITS
(``.fits``/``.fit``/``.fts``, primary or first image HDU, via astropy) or ``.npy``; one frame
``[rows, cols]`` per file, ``uint16`` only.

Manifest (CSV, first line the header): required columns ``file, X, Y, Z, U, V, W`` (file path
relative to the manifest's directory, pose in mm and degrees), optional ``exposure_ms`` and
``col0, row0`` (sensor position of the window's top-left pixel, default 0). Other columns are
refused, so a typo does not silently drop a value. Rows are frames, in acquisition order.

`grab(n)` returns the next `n` frames of the manifest in order (a cursor; `rewind()` starts
again); `frames_for_pose(pose)` returns every frame recorded at a pose, for re-analysis.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from station.devices import (
    LINEAR_AXES,
    STAGE_AXES,
    FrameStack,
    Roi,
    check_exposure_ms,
    check_window,
)
from station.errors import DeviceError, DeviceNotConnected, RunFileError

DEVICE = "camera"
REQUIRED_COLUMNS: tuple[str, ...] = ("file", *STAGE_AXES)
OPTIONAL_COLUMNS: tuple[str, ...] = ("exposure_ms", "col0", "row0")
FITS_SUFFIXES: tuple[str, ...] = (".fits", ".fit", ".fts")


def load_frame(path: str | Path) -> np.ndarray:
    """One frame file -> ``uint16 [rows, cols]``; `RunFileError` naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise RunFileError(f"frame file {path} not found: check the manifest and the directory")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            data = np.load(path, allow_pickle=False)
        elif suffix in FITS_SUFFIXES:
            data = _read_fits(path)
        else:
            data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if data is None:
                raise RunFileError(
                    f"frame file {path}: OpenCV cannot read it; use 16-bit TIFF, FITS or .npy"
                )
    except (OSError, ValueError) as exc:
        raise RunFileError(f"frame file {path} is unreadable: {exc}") from exc
    data = np.asarray(data)
    if data.ndim == 3 and data.shape[0] == 1:
        data = data[0]
    if data.dtype != np.uint16 or data.ndim != 2:
        raise RunFileError(
            f"frame file {path} holds {data.dtype} data of shape {data.shape}, not one 16-bit "
            "mono frame: record raw frames as uint16 [rows, cols] (16-bit TIFF, FITS or .npy)"
        )
    return np.ascontiguousarray(data, dtype=np.uint16)


def _read_fits(path: Path) -> np.ndarray:
    from astropy.io import fits

    with fits.open(path, memmap=False) as hdus:
        for hdu in hdus:
            if hdu.data is not None and hdu.is_image:
                data = np.asarray(hdu.data)
                return data.astype(data.dtype.newbyteorder("="))
    raise RunFileError(f"frame file {path}: no image HDU in this FITS file")


def read_manifest(path: str | Path) -> list[dict[str, Any]]:
    """Parse a manifest; every frame file must exist. Errors name the manifest and line.

    Returns one dict per frame: ``file`` (as written), ``path`` (absolute `Path`), ``line``,
    ``pose`` (``{"X": mm, ..., "W": deg}``), ``exposure_ms`` (float or None), ``col0``, ``row0``.
    """
    path = Path(path)
    if not path.is_file():
        raise RunFileError(f"manifest {path} not found: write a manifest.csv next to the frames")
    with path.open(newline="", encoding="utf-8") as stream:
        reader = csv.DictReader(stream)
        header = [name.strip() for name in reader.fieldnames or []]
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        unknown = [c for c in header if c not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS]
        if missing or unknown:
            raise RunFileError(
                f"manifest {path} line 1: header needs columns {', '.join(REQUIRED_COLUMNS)} "
                f"(optional {', '.join(OPTIONAL_COLUMNS)}); missing {missing}, unknown {unknown}"
            )
        reader.fieldnames = header
        rows = [_parse_row(path, reader.line_num, row) for row in reader]
    if not rows:
        raise RunFileError(f"manifest {path} lists no frames")
    return rows


def _parse_row(manifest: Path, line: int, row: Mapping[str, str | None]) -> dict[str, Any]:
    def where(column: str) -> str:
        return f"manifest {manifest} line {line}, column {column}"

    def cell(column: str) -> str:
        value = row.get(column)
        return "" if value is None else value.strip()

    if None in row:
        raise RunFileError(f"manifest {manifest} line {line}: more cells than header columns")
    name = cell("file")
    if not name:
        raise RunFileError(f"{where('file')}: empty file name")
    pose = {}
    for axis in STAGE_AXES:
        try:
            pose[axis] = float(cell(axis))
        except ValueError:
            raise RunFileError(f"{where(axis)}: {cell(axis)!r} is not a number") from None
        if not math.isfinite(pose[axis]):
            raise RunFileError(f"{where(axis)}: {cell(axis)!r} is not finite")
    exposure_ms = None
    if cell("exposure_ms"):
        try:
            exposure_ms = float(cell("exposure_ms"))
        except ValueError:
            raise RunFileError(
                f"{where('exposure_ms')}: {cell('exposure_ms')!r} is not a number"
            ) from None
        if not exposure_ms > 0:
            raise RunFileError(f"{where('exposure_ms')}: must be > 0, got {exposure_ms}")
    window = {}
    for column in ("col0", "row0"):
        text = cell(column) or "0"
        if not text.isdigit():
            raise RunFileError(f"{where(column)}: {text!r} is not a pixel index >= 0")
        window[column] = int(text)
    frame_path = (manifest.parent / name).resolve()
    if not frame_path.is_file():
        raise RunFileError(f"{where('file')}: frame file {frame_path} not found")
    return {
        "file": name,
        "path": frame_path,
        "line": line,
        "pose": pose,
        "exposure_ms": exposure_ms,
        **window,
    }


def poses_match(
    a: Mapping[str, float], b: Mapping[str, float], tol_mm: float, tol_deg: float
) -> bool:
    """True if every axis named in `b` agrees with `a` (linear: `tol_mm`, rotary: `tol_deg`)."""
    unknown = set(b) - set(STAGE_AXES)
    if unknown:
        raise ValueError(f"unknown stage axes {sorted(unknown)}; axes are {STAGE_AXES}")
    return all(
        abs(a[axis] - value) <= (tol_mm if axis in LINEAR_AXES else tol_deg)
        for axis, value in b.items()
    )


class FrameFileCamera:
    """Replays recorded frames (implements `station.devices.Camera`); see module docstring.

    `sensor_size_px` ``(width, height)`` of the full sensor; default: the extent of the first
    frame's window (``col0 + cols``, ``row0 + rows``). Timestamps are wall-clock seconds at `grab`.
    """

    def __init__(
        self,
        directory: str | Path,
        manifest: str = "manifest.csv",
        *,
        name: str = "camera",
        bit_depth: int = 16,
        sensor_size_px: tuple[int, int] | None = None,
    ) -> None:
        self.name = name
        self.directory = Path(directory)
        self.manifest_path = self.directory / manifest
        self.bit_depth = bit_depth
        self.width_px, self.height_px = sensor_size_px or (0, 0)
        self._sensor_size_px = sensor_size_px
        self._rows: list[dict[str, Any]] | None = None
        self._cursor = 0
        self._roi: Roi | None = None
        self._exposure_ms = float("nan")
        self._gain = float("nan")

    # ---------------------------------------------------------------- lifecycle
    def connect(self) -> None:
        """Read the manifest (all files must exist) and the first frame's size.

        A missing or broken manifest or frame is a `DeviceError` of this camera here (the
        bench names the device); the helpers themselves raise `RunFileError`.
        """
        try:
            rows = read_manifest(self.manifest_path)
            rows0 = load_frame(rows[0]["path"]).shape
        except RunFileError as error:
            raise DeviceError(self.name, str(error)) from None
        if self._sensor_size_px is None:
            self.width_px = rows[0]["col0"] + rows0[1]
            self.height_px = rows[0]["row0"] + rows0[0]
        self._rows = rows
        self._cursor = 0

    def close(self) -> None:
        self._rows = None

    def identify(self) -> str:
        rows = self._require()
        return f"frame replay of {len(rows)} frames from {self.manifest_path}"

    # ---------------------------------------------------------------- settings
    def set_exposure_ms(self, exposure_ms: float) -> None:
        """Recorded frames keep their exposure; the request is only remembered."""
        self._exposure_ms = check_exposure_ms(exposure_ms)

    def exposure_ms(self) -> float:
        """Recorded exposure of the next frame if the manifest has it, else the last one set."""
        rows = self._require()
        if self._cursor < len(rows) and rows[self._cursor]["exposure_ms"] is not None:
            return float(rows[self._cursor]["exposure_ms"])
        return self._exposure_ms

    def set_gain(self, gain: float) -> None:
        self._gain = float(gain)

    def set_roi(self, roi: Roi | None) -> None:
        """Crop the recorded windows to `roi` (sensor coordinates); None: as recorded.

        Without `sensor_size_px` the sensor size is known only after `connect()`.
        """
        if roi is not None:
            if self._sensor_size_px is None:
                self._require()
            check_window(roi, self.width_px, self.height_px, self.name)
        self._roi = roi

    def roi(self) -> Roi:
        return self._roi or Roi(0, 0, self.width_px, self.height_px)

    # ---------------------------------------------------------------- frames
    def rewind(self) -> None:
        """Make `grab` start again at the first frame."""
        self._cursor = 0

    def remaining(self) -> int:
        return len(self._require()) - self._cursor

    def poses(self) -> list[dict[str, float]]:
        """The distinct poses of the manifest, in order of first appearance."""
        out: list[dict[str, float]] = []
        for row in self._require():
            if not any(poses_match(p, row["pose"], 0.0, 0.0) for p in out):
                out.append(row["pose"])
        return out

    def grab(self, n_frames: int) -> FrameStack:
        """The next `n_frames` frames of the manifest (`RunFileError` if fewer remain)."""
        if n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        rows = self._require()
        if self._cursor + n_frames > len(rows):
            raise RunFileError(
                f"{self.manifest_path}: asked {n_frames} frames, {len(rows) - self._cursor} "
                "remain; call rewind() or grab fewer"
            )
        stack = self._stack(rows[self._cursor : self._cursor + n_frames])
        self._cursor += n_frames
        return stack

    def frames_for_pose(
        self, pose: Mapping[str, float], tol_mm: float = 1e-4, tol_deg: float = 1e-5
    ) -> FrameStack:
        """Every frame recorded at `pose` (the axes it names, within the tolerances)."""
        rows = [r for r in self._require() if poses_match(r["pose"], pose, tol_mm, tol_deg)]
        if not rows:
            raise RunFileError(f"{self.manifest_path}: no frame recorded at pose {dict(pose)}")
        return self._stack(rows)

    def _require(self) -> list[dict[str, Any]]:
        if self._rows is None:
            raise DeviceNotConnected(DEVICE, "the frame replay is not open: call connect() first")
        return self._rows

    def _stack(self, rows: Sequence[dict[str, Any]]) -> FrameStack:
        windows = []
        for row in rows:
            frame = load_frame(row["path"])
            recorded = Roi(row["col0"], row["row0"], frame.shape[1], frame.shape[0])
            windows.append(self._crop(frame, recorded, row))
        shapes = {(w[1].col0, w[1].row0, w[0].shape) for w in windows}
        if len(shapes) > 1:
            raise RunFileError(
                f"{self.manifest_path} lines {rows[0]['line']}-{rows[-1]['line']}: frames have "
                "different windows; grab them in separate calls or set a common ROI"
            )
        exposures = [row["exposure_ms"] for row in rows]
        metadata = {
            "files": [str(row["path"]) for row in rows],
            "poses": [dict(row["pose"]) for row in rows],
            "exposure_ms": exposures[0] if len(set(exposures)) == 1 else exposures,
            "gain": self._gain,
            "source": str(self.manifest_path),
        }
        return FrameStack(
            frames=np.stack([w[0] for w in windows]),
            timestamps_s=np.full(len(rows), time.time()),
            roi=windows[0][1],
            metadata=metadata,
        )

    def _crop(self, frame: np.ndarray, recorded: Roi, row: dict[str, Any]) -> tuple[Any, Roi]:
        roi = self._roi
        if roi is None:
            return frame, recorded
        c0, r0 = roi.col0 - recorded.col0, roi.row0 - recorded.row0
        if c0 < 0 or r0 < 0 or c0 + roi.width > recorded.width or r0 + roi.height > recorded.height:
            raise RunFileError(
                f"manifest line {row['line']} ({row['file']}): {roi} is outside the recorded "
                f"window {recorded}; set a ROI inside it or set_roi(None)"
            )
        return frame[r0 : r0 + roi.height, c0 : c0 + roi.width], roi
