"""File primitives of the run format: JSON helpers and crash-safe (atomic, fsync'd) writes.

An atomic write goes to a temporary name beside the target (``.NAME.tmp-PID``), is flushed and
fsync'd, renamed over the target (``os.replace``) and the folder is fsync'd: a file under its
final name is always complete. Leaf module: imports nothing from the project.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

TMP_MARK = ".tmp-"


def to_jsonable(value: Any) -> Any:
    """`json.dumps` default: numpy scalars/arrays -> Python numbers/lists, paths -> str."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable in a run file")


def dumps(value: Any, *, indent: int | None = None) -> str:
    """JSON text of `value` (strict: NaN/inf allowed as in Python's json, numpy converted)."""
    return json.dumps(value, default=to_jsonable, indent=indent, sort_keys=indent is not None)


def json_normalise(value: Any) -> Any:
    """`value` as it reads back from a run file (tuples -> lists, numpy -> Python)."""
    return json.loads(dumps(value))


def utc_now_iso() -> str:
    """Current UTC time, ISO 8601 with microseconds and a trailing ``Z``."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def fsync_dir(path: Path) -> None:
    """fsync a folder (makes a rename in it durable); silently skipped where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def is_tmp_name(name: str) -> bool:
    """Whether `name` is a temporary file an interrupted atomic write left behind."""
    return name.startswith(".") and TMP_MARK in name


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` via a temp file, fsync, rename, fsync of the folder."""
    tmp = _tmp_name(path)
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def atomic_write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write an uncompressed ``.npz`` of `arrays` atomically (temp, fsync, rename)."""
    tmp = _tmp_name(path)
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def last_byte(path: Path) -> bytes:
    """The last byte of a non-empty file."""
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1)


__all__ = [
    "atomic_write_npz",
    "atomic_write_text",
    "dumps",
    "fsync_dir",
    "is_tmp_name",
    "json_normalise",
    "last_byte",
    "to_jsonable",
    "utc_now_iso",
]
