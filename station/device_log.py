"""Logs of the bytes exchanged with a device, for the run file.

A `DeviceLog` is handed to a driver as its transcript before any run exists; it
keeps the lines in memory (bounded) until `attach(path)` gives it a file, then
writes through (line-buffered, so a crash loses at most the line in progress).
It accepts both call styles drivers use: ``log("line")`` and ``log.write("line\\n")``.
"""

from __future__ import annotations

import collections
import threading
from pathlib import Path
from typing import TextIO

MAX_BUFFERED_LINES = 10_000


class DeviceLog:
    """Transcript sink of one device (see module docstring)."""

    def __init__(self, device: str) -> None:
        self.device = device
        self._buffer: collections.deque[str] = collections.deque(maxlen=MAX_BUFFERED_LINES)
        self._file: TextIO | None = None
        self._lock = threading.Lock()

    def __call__(self, line: str) -> None:
        self.write(line if line.endswith("\n") else line + "\n")

    def write(self, text: str) -> None:
        with self._lock:
            if self._file is not None:
                self._file.write(text)
                self._file.flush()
            else:
                self._buffer.append(text)

    def flush(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.flush()

    def attach(self, path: Path) -> None:
        """Write to `path` from now on (appending), starting with what was buffered."""
        with self._lock:
            if self._file is not None:
                self._file.close()
            self._file = open(path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115
            self._file.writelines(self._buffer)
            self._buffer.clear()

    def tail(self, n: int = 20) -> list[str]:
        """Last `n` buffered lines (before a file is attached)."""
        with self._lock:
            return list(self._buffer)[-n:]

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
