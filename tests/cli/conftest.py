"""Shared helpers of the CLI tests: the real `station` command, in-process (click's CliRunner)
or as a subprocess (`python -m station`), on the shipped simulated benches."""

from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from station.app.cli import main
from station.configs import CONFIGS_DIR

REPO = Path(__file__).resolve().parents[2]
CONFIGS = CONFIGS_DIR  # the shipped configs, package data
CAO = CONFIGS / "sim-cao2019.toml"
HE = CONFIGS / "sim-he2011.toml"


def station(*args: str | Path) -> Result:
    """Run `station ARGS...` in-process; bugs (unexpected exceptions) propagate."""
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def station_process(*args: str | Path, **kwargs) -> subprocess.Popen:
    """Start `python -m station ARGS...` in its own session (stdout/stderr piped, bytes)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "station", *map(str, args)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        **kwargs,
    )


def read_until(proc: subprocess.Popen, marker: str, timeout_s: float) -> str:
    """Read the process's stdout until `marker` appears (or fail after `timeout_s`)."""
    fd = proc.stdout.fileno()
    text = ""
    deadline = time.monotonic() + timeout_s
    while marker not in text:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"{marker!r} not printed within {timeout_s} s; got {text!r}")
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            chunk = os.read(fd, 65536)
            if not chunk:
                raise AssertionError(f"process ended before printing {marker!r}: {text!r}")
            text += chunk.decode()
    return text


def stop_process(proc: subprocess.Popen) -> None:
    """Cleanup: kill the process (and its session) if it still runs, then reap it."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, 9)
        except ProcessLookupError:
            pass
    proc.wait(timeout=10)
    proc.stdout.close()
    proc.stderr.close()


def closed_port() -> int:
    """A 127.0.0.1 TCP port nobody listens on (bound, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def runs_rows(output: str) -> list[list[str]]:
    """The body rows of the `station runs` table, wrapped cells joined."""
    rows: list[list[str]] = []
    for line in output.splitlines():
        if not line.startswith("│"):
            continue
        cells = [cell.strip() for cell in line.strip("│").split("│")]
        if cells[0] or not rows:
            rows.append(cells)
        else:  # continuation of a wrapped row
            rows[-1] = [" ".join(filter(None, pair)) for pair in zip(rows[-1], cells)]
    return rows


def runs_row(output: str, run_name: str) -> list[str]:
    rows = [row for row in runs_rows(output) if row[0].replace(" ", "") == run_name]
    assert len(rows) == 1, output
    return rows[0]


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory) -> tuple[Result, Path]:
    """One reference-psf run through the CLI, as an operator starts it (shared, read-only)."""
    out = tmp_path_factory.mktemp("runs")
    result = station(
        "run", "reference-psf", "--config", CAO, "--out", out,
        "-p", "frames_per_position=2", "--progress", "plain",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    run_dirs = [p for p in out.iterdir() if (p / "run.json").is_file()]
    assert len(run_dirs) == 1, run_dirs
    return result, run_dirs[0]
