"""The checksum index of a run (``checksums.jsonl``): reading it, checking files against it,
`station verify`.

Every file a run writes is recorded at write time (`station.files.record_written`): one JSON
line ``{"path", "sha256", "size_bytes", "written_utc"}`` per write, paths relative to the run
folder. A file rewritten on purpose (results.json after a re-analysis) gets a new line; the
latest line of a path is the one that counts. A file that grows by lines (events.jsonl, the
device logs) is recorded by its prefix: ``"growing": true``, the hash of its first
``size_bytes`` bytes, its number of complete ``lines`` and the ``torn_lines`` (0-based) that
were not well-formed when recorded. A file removed on purpose (an earlier result moved to
``results/previous/NNN/``) gets ``"removed": true``. Layout in docs/run-format.md.

Core module: imports `station.files` and `station.errors` only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from station.errors import RunFileDamaged
from station.files import (
    INDEX_FILE,
    INDEX_STOP_FILE,
    append_index,
    file_sha256,
    growing_record,
    index_path_of,
    index_time,
    is_growing,
    line_well_formed,
    sha256_hex,
)

LOCK_NAME = ".lock"
NOT_INDEXED = (
    "not indexed: written before checksums.jsonl existed (or by another tool); nothing to "
    "check its files against"
)


@dataclass(frozen=True)
class Record:
    """One line of the index (see the module docstring); `line` is its 1-based line number."""

    path: str
    written_utc: str
    sha256: str = ""
    size_bytes: int = 0
    growing: bool = False
    lines: int = 0
    torn_lines: tuple[int, ...] = ()
    removed: bool = False
    line: int = 0

    @classmethod
    def from_json(cls, obj: Any, line: int) -> Record | None:
        """The record of a parsed index line, None if it is not a well-formed record."""
        if not isinstance(obj, dict):
            return None
        path, when = obj.get("path"), obj.get("written_utc")
        if not isinstance(path, str) or not path or not isinstance(when, str):
            return None
        if obj.get("removed") is True:
            return cls(path, when, removed=True, line=line)
        digest, size = obj.get("sha256"), obj.get("size_bytes")
        if not isinstance(digest, str) or len(digest) != 64 or not _is_count(size):
            return None
        if obj.get("growing") is True:
            lines, torn = obj.get("lines"), obj.get("torn_lines", [])
            if not _is_count(lines) or not isinstance(torn, list):
                return None
            if not all(_is_count(k) for k in torn):
                return None
            return cls(path, when, digest, size, True, lines, tuple(torn), line=line)
        return cls(path, when, digest, size, line=line)

    def as_json(self) -> dict[str, Any]:
        """The record as an index line (without its line number)."""
        if self.removed:
            return {"path": self.path, "removed": True, "written_utc": self.written_utc}
        out: dict[str, Any] = {
            "path": self.path,
            "sha256": self.sha256,
            "size_bytes": self.size_bytes,
            "written_utc": self.written_utc,
        }
        if self.growing:
            out.update(growing=True, lines=self.lines, torn_lines=list(self.torn_lines))
        return out


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


class Index:
    """The index of folder `root`, read incrementally (only lines appended since the last
    `refresh` are parsed). `latest` maps a path to its latest record; `bad_lines` lists the
    1-based numbers of lines that are not well-formed records."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.path = self.root / INDEX_FILE
        self._offset = 0
        self._size = -1
        self.n_lines = 0
        self.latest: dict[str, Record] = {}
        self.bad_lines: list[int] = []

    @property
    def exists(self) -> bool:
        return self.path.is_file()

    def refresh(self) -> Index:
        """Read what was appended since the last call (everything again if the file shrank)."""
        try:
            size = self.path.stat().st_size
        except OSError:
            self.__init__(self.root)
            return self
        if size == self._size:
            return self
        if size < self._offset:
            self.__init__(self.root)
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            data = f.read()
        end = data.rfind(b"\n") + 1
        for raw in data[:end].split(b"\n")[:-1]:
            self.n_lines += 1
            record = _parse_line(raw, self.n_lines)
            if record is None:
                self.bad_lines.append(self.n_lines)
            else:
                self.latest[record.path] = record
        self._offset += end
        self._size = size
        return self

    @staticmethod
    def parse_line(line: str) -> Record | None:
        """The record of one index line, None if it is not a well-formed record."""
        return _parse_line(line.encode("utf-8"), 0)

    def record(self, rel: str) -> Record | None:
        """The latest record of `rel` (None if the path has none or was removed)."""
        self.refresh()
        found = self.latest.get(rel)
        return None if found is None or found.removed else found


def _parse_line(raw: bytes, line: int) -> Record | None:
    try:
        return Record.from_json(json.loads(raw.decode("utf-8")), line)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None


# --------------------------------------------------------------------------- checking files
def check_bytes(rel: str, data: bytes, record: Record, check_lines: bool = True) -> str | None:
    """What is wrong with the bytes `data` of file `rel` against its `record`; None if nothing.

    A growing file is checked by its recorded prefix and, with `check_lines`, line by line
    (every complete line well-formed but the recorded torn ones, at least the recorded count).
    """
    when = f"(written {record.written_utc})"
    n = len(data)
    if not record.growing:
        if n < record.size_bytes:
            return f"truncated: {n} of {record.size_bytes} bytes {when}"
        if n > record.size_bytes:
            return f"altered: {n} bytes where {record.size_bytes} were written {when}"
        if sha256_hex(data) != record.sha256:
            return f"SHA-256 mismatch {when}"
        return None
    if n < record.size_bytes:
        return f"truncated: {n} of at least {record.size_bytes} bytes {when}"
    if sha256_hex(data[: record.size_bytes]) != record.sha256:
        return f"SHA-256 mismatch in its first {record.size_bytes} bytes {when}"
    if not check_lines:
        return None
    end = data.rfind(b"\n") + 1
    lines = data[:end].split(b"\n")[:-1]
    if len(lines) < record.lines:
        return f"{len(lines)} lines where {record.lines} were recorded {when}"
    allowed = set(record.torn_lines)
    for k, line in enumerate(lines):
        if k not in allowed and not line_well_formed(rel, line):
            return f"line {k + 1} is not well-formed {'JSON' if rel.endswith('.jsonl') else 'text'}"
    return None


def check_file(root: Path, rel: str, record: Record, check_lines: bool = True) -> str | None:
    """What is wrong with file `root/rel` against its `record`; None if nothing."""
    path = Path(root) / rel
    if not path.is_file():
        return f"missing (written {record.written_utc})"
    if record.growing:
        return check_bytes(rel, path.read_bytes(), record, check_lines)
    size, when = path.stat().st_size, f"(written {record.written_utc})"
    if size < record.size_bytes:  # the size alone tells, without hashing
        return f"truncated: {size} of {record.size_bytes} bytes {when}"
    if size > record.size_bytes:
        return f"altered: {size} bytes where {record.size_bytes} were written {when}"
    digest, _ = file_sha256(path)
    return f"SHA-256 mismatch {when}" if digest != record.sha256 else None


def read_checked(root: Path, rel: str, index: Index | None = None) -> bytes:
    """The bytes of run file `root/rel`, checked against the run's index when it records the
    file; a missing or altered file raises `RunFileDamaged` naming it. Of a growing file only
    the recorded prefix is checked (lines after it may be torn by a crash: readers skip them)."""
    root = Path(root)
    index = index if index is not None else Index(root)
    record = index.record(rel) if index.exists else None
    path = root / rel
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        when = f" (written {record.written_utc})" if record is not None else ""
        raise RunFileDamaged(path, f"missing{when}", root) from None
    except OSError as exc:
        raise RunFileDamaged(path, f"unreadable ({exc})", root) from None
    if record is not None:
        problem = check_bytes(rel, data, record, check_lines=False)
        if problem:
            raise RunFileDamaged(path, problem, root)
    return data


def check_recorded(root: Path, rels: Iterable[str], index: Index | None = None) -> None:
    """Raise `RunFileDamaged` for the first of the files `rels` that its index records and
    that is missing or altered (files the index does not record are not checked here)."""
    index = index if index is not None else Index(root)
    if not index.exists:
        return
    for rel in rels:
        record = index.record(rel)
        if record is not None:
            problem = check_file(root, rel, record)
            if problem:
                raise RunFileDamaged(Path(root) / rel, problem, root)


def recorded_under(index: Index, prefix: str) -> list[str]:
    """Paths the index holds (not removed) under folder `prefix` (e.g. ``"steps/"``)."""
    index.refresh()
    return sorted(
        rel for rel, rec in index.latest.items() if rel.startswith(prefix) and not rec.removed
    )


# --------------------------------------------------------------------------- recording
def record_growing(root: Path, rels: Iterable[str], index: Index | None = None) -> None:
    """Append a record of each growing file `rels` of `root` that grew since its latest record.

    A file whose recorded prefix no longer matches is left unrecorded, so the damage stays
    visible to `station verify`.
    """
    root = Path(root)
    index = index if index is not None else Index(root)
    if not index.exists:
        return
    for rel in rels:
        path = root / rel
        if not path.is_file() or not is_growing(rel):
            continue
        previous = index.record(rel)
        if previous is not None and check_file(root, rel, previous, False) is not None:
            continue
        record = growing_record(path, rel)
        if previous is None or record["size_bytes"] != previous.size_bytes:
            append_index(root, record)


def growing_files(root: Path) -> list[str]:
    """The growing files of run folder `root` that exist (events log, device logs)."""
    root = Path(root)
    found = [rel for rel in ("events.jsonl",) if (root / rel).is_file()]
    devices = root / "devices"
    if devices.is_dir():
        found += [f"devices/{p.name}" for p in sorted(devices.iterdir()) if p.is_file()]
    return [rel for rel in found if index_path_of(root, root / rel) is not None]


def sync_written(root: Path, folder: str, since_s: float, index: Index | None = None) -> int:
    """Record the files under `root/folder` written (modified) at or after `since_s` (epoch s)
    whose content differs from their latest record, and the removal of recorded files that are
    gone; for writers that do not go through `station.files` (the report). Returns the number
    of records appended. Files older than `since_s` are left as they are (a damaged old file
    is never recorded as good)."""
    root = Path(root)
    index = index if index is not None else Index(root)
    if not index.exists:
        return 0
    appended = 0
    base = root / folder
    present = set()
    for path in sorted(_files_below(base)):
        rel = index_path_of(root, path)
        if rel is None:
            continue
        present.add(rel)
        if path.stat().st_mtime < since_s - 1.0:
            continue
        digest, size = file_sha256(path)
        previous = index.record(rel)
        if previous is None or previous.sha256 != digest or previous.size_bytes != size:
            when = index_time()
            append_index(
                root, {"path": rel, "sha256": digest, "size_bytes": size, "written_utc": when}
            )
            appended += 1
    for rel in recorded_under(index, f"{folder.rstrip('/')}/"):
        if rel not in present:
            append_index(root, {"path": rel, "removed": True, "written_utc": index_time()})
            appended += 1
    return appended


def move_recorded(root: Path, src_rel: str, dst_rel: str, index: Index | None = None) -> None:
    """Move run file `src_rel` to `dst_rel` (same file system: a rename), carrying its latest
    record to the new path (so a damaged file stays damaged in the index) and recording the
    removal of the old path."""
    root = Path(root)
    index = index if index is not None else Index(root)
    src, dst = root / src_rel, root / dst_rel
    dst.parent.mkdir(parents=True, exist_ok=True)
    previous = index.record(src_rel) if index.exists else None
    os.replace(src, dst)
    if not index.exists:
        return
    if previous is not None:
        moved = {**previous.as_json(), "path": dst_rel, "moved_from": src_rel}
    else:
        digest, size = file_sha256(dst)
        moved = {"path": dst_rel, "sha256": digest, "size_bytes": size}
        moved["written_utc"] = index_time()
    append_index(root, moved)
    append_index(root, {"path": src_rel, "removed": True, "written_utc": index_time()})


# --------------------------------------------------------------------------- verify
@dataclass
class VerifyReport:
    """What `station verify` found for one run folder or export file.

    `indexed` is False for a run written before the index existed (nothing to check against:
    not an error). `problems` are ``(file, what is wrong)``; `n_files` the files checked.
    """

    target: Path
    indexed: bool = True
    n_files: int = 0
    problems: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    unit: str = "files"

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def verdict(self) -> str:
        """One word for a table column: OK, BROKEN (n) or not indexed."""
        if not self.indexed:
            return "not indexed"
        return "OK" if self.ok else f"BROKEN ({len(self.problems)})"

    def lines(self) -> list[str]:
        """The report as text lines, one per problem."""
        if not self.indexed:
            return [f"{self.target}: {NOT_INDEXED}", *self.notes]
        if self.ok:
            return [f"{self.target}: OK ({self.n_files} {self.unit})", *self.notes]
        head = f"{self.target}: {len(self.problems)} problem(s) in {self.n_files} {self.unit}"
        return [head, *(f"  {rel}: {text}" for rel, text in self.problems), *self.notes]


def _files_below(folder: Path) -> Iterator[Path]:
    if not folder.is_dir():
        return
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            yield Path(dirpath) / name


def sub_runs(root: Path) -> list[Path]:
    """Immediate sub-folders of `root` that are runs of their own (a `full` run's parts)."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(
        child
        for child in root.iterdir()
        if child.is_dir()
        and not child.name.startswith(".")
        and ((child / INDEX_STOP_FILE).is_file() or (child / INDEX_FILE).is_file())
    )


def verify_folder(root: Path) -> VerifyReport:
    """Check every file of the run folder `root` (sub-runs excluded) against its index."""
    root = Path(root)
    report = VerifyReport(root)
    index = Index(root)
    if not index.exists:
        report.indexed = False
        return report
    index.refresh()
    for line in index.bad_lines:
        report.problems.append((INDEX_FILE, f"line {line} is not a well-formed record"))
    tail = index.path.read_bytes()[index._offset :] if index.path.is_file() else b""
    if tail.strip():
        report.notes.append(f"  {INDEX_FILE}: its last line is incomplete (a writer was stopped)")
    nested = {child.name for child in sub_runs(root)}
    for rel, record in sorted(index.latest.items()):
        if record.removed:
            continue
        report.n_files += 1
        problem = check_file(root, rel, record)
        if problem:
            report.problems.append((rel, problem))
    for path in _files_below(root):
        rel = index_path_of(root, path)
        if rel is None or rel.split("/")[0] in nested:
            continue
        found = index.latest.get(rel)
        if found is None and is_growing(rel):  # recorded when its writer closes it
            report.notes.append(
                f"  {rel}: not recorded yet (its writer never closed it: running or crashed)"
            )
        elif found is None or found.removed:
            report.problems.append(
                (rel, f"not in {INDEX_FILE} (written outside the station, or its record lost)")
            )
    report.n_files += 1  # the index itself, checked line by line above
    return report


def verify_run(root: Path) -> list[VerifyReport]:
    """`station verify RUN`: the run folder and each of its sub-runs (a `full` run)."""
    root = Path(root)
    if not root.is_dir():
        raise RunFileDamaged(root, "no such run folder", root)
    reports = []
    if (root / INDEX_FILE).is_file() or (root / INDEX_STOP_FILE).is_file() or not sub_runs(root):
        reports.append(verify_folder(root))
    for child in sub_runs(root):
        reports.append(verify_folder(child))
    return reports


__all__ = [
    "NOT_INDEXED",
    "Index",
    "Record",
    "VerifyReport",
    "check_bytes",
    "check_file",
    "check_recorded",
    "growing_files",
    "move_recorded",
    "read_checked",
    "record_growing",
    "recorded_under",
    "sub_runs",
    "sync_written",
    "verify_folder",
    "verify_run",
]
