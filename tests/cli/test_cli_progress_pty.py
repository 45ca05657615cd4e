"""The rich progress bar on a real terminal: `station run ... --progress rich` in a
pseudo-terminal shows the current action of each step and of the analysis."""

from __future__ import annotations

import fcntl
import os
import re
import select
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

from station.app.presets import cli_args, preset

from .conftest import CAO, REPO

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Za-z0-9]|\r")


def _run_in_pty(args: list[str], timeout_s: float = 120.0) -> tuple[int, str]:
    """Run `python -m station ARGS` with a 120 x 40 pseudo-terminal as stdout and stderr;
    returns (exit code, everything it wrote with the terminal escapes removed)."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "TERM": "xterm-256color"}
    for key in ("NO_COLOR", "TTY_INTERACTIVE", "TTY_COMPATIBLE", "COLUMNS", "LINES"):
        env.pop(key, None)  # rich reads these before the terminal itself
    proc = subprocess.Popen(
        [sys.executable, "-m", "station", *args],
        cwd=REPO,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=slave,
        stderr=slave,
        start_new_session=True,
    )
    os.close(slave)
    chunks: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            left = deadline - time.monotonic()
            assert left > 0, f"no end within {timeout_s} s: {b''.join(chunks)[-2000:]!r}"
            ready, _, _ = select.select([master], [], [], min(left, 1.0))
            if not ready:
                if proc.poll() is not None:
                    break
                continue
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not chunk:
                break
            chunks.append(chunk)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait(timeout=10)
        os.close(master)
    return code, ANSI.sub("\n", b"".join(chunks).decode("utf-8", "replace"))


def _reference_run_args(out: Path, name: str, progress: str) -> list[str]:
    """`station run reference-psf` on the tiny preset, as an operator types it."""
    return [
        "run", "reference-psf", "--config", str(CAO), "--out", str(out), "--name", name,
        *cli_args(preset("reference-psf", "tiny")), "--progress", progress, "--no-report",
    ]  # fmt: skip


def test_rich_progress_shows_each_action_on_a_terminal(tmp_path):
    code, text = _run_in_pty(_reference_run_args(tmp_path, "r", "rich"))
    assert code == 0, text[-3000:]
    assert "Traceback" not in text
    for action in ("moving", "settling", "exposing 2 frames", "analysing: registering the grid"):
        assert action in text, f"{action!r} not shown; output ends {text[-2000:]!r}"
    # the action sits on the step line: "step N: <label> · <action>"
    assert re.search(r"step \d+: .+ · exposing 2 frames", text), text[-2000:]
    assert "success: 18 steps done" in text


def test_plain_progress_prints_each_action(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "station", *_reference_run_args(tmp_path, "p", "plain")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert "  step 3: moving" in lines and "  step 3: exposing 2 frames" in lines
    assert "  analysing: registering the grid" in lines
    # step 3's actions come before its own line, in the order they happen
    done = next(i for i, line in enumerate(lines) if line.startswith("[3/18]"))
    assert lines[done - 4 : done] == [
        "  step 3: moving",
        "  step 3: settling",
        "  step 3: waiting for the collimator",
        "  step 3: exposing 2 frames",
    ]
