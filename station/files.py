"""File primitives of the run format: JSON helpers and crash-safe (atomic, fsync'd) writes.

An atomic write goes to a temporary name beside the target (``.NAME.tmp-PID``), is flushed and
fsync'd, renamed over the target (``os.replace``) and the folder is fsync'd: a file under its
final name is always complete. Leaf module: imports nothing from the project.

Every atomic write into a folder that holds a checksum index (``checksums.jsonl``, made by
`station.runfile.Run.create`) also appends the file's SHA-256 to that index, fsync'd, right after
the rename (`record_written`). Reading and checking the index is `station.integrity`.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

TMP_MARK = ".tmp-"
INDEX_FILE = "checksums.jsonl"
INDEX_STOP_FILE = "run.json"  # a run folder without an index: nothing is recorded above it
INDEX_SEARCH_DEPTH = 4  # folders searched upwards from a written file for its index
# Files that grow by appended lines: recorded by their prefix (hash of the first size_bytes
# bytes) and line count, not by a hash of the whole file.
GROWING_FILES = ("events.jsonl",)
GROWING_FOLDERS = ("devices",)
HASH_CHUNK_BYTES = 1 << 20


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


def atomic_write_bytes(path: Path, data: bytes, record: bool = True) -> None:
    """Write `data` to `path` via a temp file, fsync, rename, fsync of the folder; recorded
    in the folder's checksum index if it has one (`record_written`), unless `record` is False
    (the caller records it, e.g. a copy that keeps an earlier file's record)."""
    path = Path(path)
    tmp = _tmp_name(path)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
    if record:
        record_written(path, data)


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` (UTF-8) atomically, as `atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write an uncompressed ``.npz`` of `arrays` atomically (temp, fsync, rename); recorded
    in the folder's checksum index if it has one."""
    path = Path(path)
    tmp = _tmp_name(path)
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    digest, size = file_sha256(tmp)
    os.replace(tmp, path)
    fsync_dir(path.parent)
    record_written(path, digest=digest, size_bytes=size)


# --------------------------------------------------------------------------- checksum index
def sha256_hex(data: bytes) -> str:
    """SHA-256 of `data`, lowercase hex."""
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: Path, limit_bytes: int | None = None) -> tuple[str, int]:
    """(SHA-256 hex, bytes hashed) of a file, or of its first `limit_bytes` bytes."""
    digest = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        while limit_bytes is None or n < limit_bytes:
            want = (
                HASH_CHUNK_BYTES if limit_bytes is None else min(HASH_CHUNK_BYTES, limit_bytes - n)
            )
            chunk = f.read(want)
            if not chunk:
                break
            digest.update(chunk)
            n += len(chunk)
    return digest.hexdigest(), n


def index_root(path: Path) -> Path | None:
    """The folder whose checksum index records `path`: the nearest folder above `path` that
    holds ``checksums.jsonl`` (searching `INDEX_SEARCH_DEPTH` levels, stopping at a run
    folder without one); None if there is none."""
    folder = Path(path).parent
    for _ in range(INDEX_SEARCH_DEPTH):
        if (folder / INDEX_FILE).is_file():
            return folder
        if (folder / INDEX_STOP_FILE).is_file() or folder.parent == folder:
            return None
        folder = folder.parent
    return None


def index_path_of(root: Path, path: Path) -> str | None:
    """`path` relative to the index `root` (POSIX), or None for a file the index never holds
    (the index itself, hidden names: temp files, staging folders, the lock)."""
    try:
        rel = Path(path).relative_to(root)
    except ValueError:
        return None
    if rel.as_posix() == INDEX_FILE or any(part.startswith(".") for part in rel.parts):
        return None
    return rel.as_posix()


def is_growing(rel: str) -> bool:
    """Whether the run file `rel` (relative POSIX path) grows by appended lines."""
    parts = rel.split("/")
    return rel in GROWING_FILES or (len(parts) == 2 and parts[0] in GROWING_FOLDERS)


def append_index(root: Path, record: Mapping[str, Any]) -> None:
    """Append one record to ``root/checksums.jsonl``, flushed and fsync'd (a line cut by a
    crash is ended with a newline first, so it stays one bad line)."""
    path = Path(root) / INDEX_FILE
    needs_newline = path.exists() and path.stat().st_size > 0 and last_byte(path) != b"\n"
    with open(path, "a", encoding="utf-8") as f:
        f.write(("\n" if needs_newline else "") + json.dumps(dict(record), sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def index_time() -> str:
    """The index's time stamp: UTC, whole seconds, ISO 8601 with ``Z``."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def growing_record(path: Path, rel: str) -> dict[str, Any]:
    """The index record of a file that grows by lines: its size, the hash of that prefix,
    the number of complete lines and which of them are not well-formed (torn by a crash)."""
    data = Path(path).read_bytes()
    end = data.rfind(b"\n") + 1  # complete lines only: a line being written is not recorded
    lines = data[:end].split(b"\n")[:-1]
    torn = [k for k, line in enumerate(lines) if not line_well_formed(rel, line)]
    return {
        "path": rel,
        "growing": True,
        "sha256": sha256_hex(data[:end]),
        "size_bytes": end,
        "lines": len(lines),
        "torn_lines": torn,
        "written_utc": index_time(),
    }


def line_well_formed(rel: str, line: bytes) -> bool:
    """A line of a growing file is well-formed: UTF-8 text, and a JSON object in ``.jsonl``."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        return False
    if not rel.endswith(".jsonl"):
        return True
    if not text.strip():
        return True
    try:
        return isinstance(json.loads(text), dict)
    except json.JSONDecodeError:
        return False


def record_written(
    path: Path,
    data: bytes | None = None,
    *,
    digest: str | None = None,
    size_bytes: int | None = None,
) -> None:
    """Record the file just written at `path` in its folder's checksum index, if any.

    Give the bytes written (`data`) or their `digest` and `size_bytes`; else the file is read.
    A growing file (`is_growing`) is recorded by `growing_record`.
    """
    root = index_root(path)
    rel = index_path_of(root, path) if root is not None else None
    if root is None or rel is None:
        return
    if is_growing(rel):
        append_index(root, growing_record(path, rel))
        return
    if data is not None:
        digest, size_bytes = sha256_hex(data), len(data)
    elif digest is None or size_bytes is None:
        digest, size_bytes = file_sha256(path)
    record = {"path": rel, "sha256": digest, "size_bytes": size_bytes, "written_utc": index_time()}
    append_index(root, record)


def record_removed(path: Path) -> None:
    """Record in its folder's index that the file `path` was removed on purpose."""
    root = index_root(path)
    rel = index_path_of(root, path) if root is not None else None
    if root is not None and rel is not None:
        append_index(root, {"path": rel, "removed": True, "written_utc": index_time()})


def last_byte(path: Path) -> bytes:
    """The last byte of a non-empty file."""
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1)


__all__ = [
    "INDEX_FILE",
    "append_index",
    "atomic_write_bytes",
    "atomic_write_npz",
    "atomic_write_text",
    "dumps",
    "file_sha256",
    "fsync_dir",
    "growing_record",
    "index_path_of",
    "index_root",
    "index_time",
    "is_growing",
    "is_tmp_name",
    "json_normalise",
    "last_byte",
    "line_well_formed",
    "record_removed",
    "record_written",
    "sha256_hex",
    "to_jsonable",
    "utc_now_iso",
]
