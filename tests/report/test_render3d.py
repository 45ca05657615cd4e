"""3-D renders: real off-screen render once, and every way the render child can fail."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from matplotlib.image import imread

from procedures.registry import BUILT_IN
from station.report import render3d
from station.report import write_report as _write_report


def write_report(run_dir, out_dir=None, **options):
    """The report with the built-in procedures handed in (as `station report` does)."""
    return _write_report(run_dir, out_dir, procedures=BUILT_IN, **options)


CRASH = "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)"


def test_real_renders_are_written_and_embedded(good_run: Path) -> None:
    paths = write_report(good_run)
    assert paths.renders_missing == {}
    assert set(paths.renders) == {"epsf_3d", "distortion_3d"}
    for path in paths.renders.values():
        image = imread(path)
        assert image.shape[0] > 100 and image.shape[1] > 100
        assert float(np.std(image[..., :3])) > 0.02  # not a blank frame
    html = paths.html.read_text(encoding="utf-8")
    assert html.count("data:image/png;base64,") == 6  # 4 plots + 2 renders
    assert "3-D render missing" not in html


def test_crashing_probe_is_reported_not_fatal(good_run: Path, monkeypatch) -> None:
    monkeypatch.setattr(render3d, "child_command", lambda args: [sys.executable, "-c", CRASH])
    paths = write_report(good_run)
    assert paths.verdict == "PASS"
    assert paths.renders == {}
    assert set(paths.renders_missing) == {"epsf_3d", "distortion_3d"}
    html = paths.html.read_text(encoding="utf-8")
    assert html.count("3-D render missing") == 2
    assert "killed by SIGSEGV" in html
    assert "libegl1" in html  # says what to install
    assert html.count("data:image/png;base64,") == 4  # the 2-D plots are all there


def test_render_child_crash_after_a_good_probe(good_run: Path, monkeypatch) -> None:
    def command(args: list[str]) -> list[str]:
        return [sys.executable, "-c", "pass" if "--probe" in args else CRASH]

    monkeypatch.setattr(render3d, "child_command", command)
    paths = write_report(good_run)
    reasons = set(paths.renders_missing.values())
    assert reasons == {"the render process was killed by SIGSEGV"}


def test_probe_timeout_and_exit_code(monkeypatch) -> None:
    monkeypatch.setattr(
        render3d,
        "child_command",
        lambda args: [sys.executable, "-c", "import time; time.sleep(30)"],
    )
    works, reason = render3d.probe(timeout_s=0.5)
    assert not works and "did not finish within 0.5 s" in reason
    monkeypatch.setattr(
        render3d,
        "child_command",
        lambda args: [sys.executable, "-c", "raise SystemExit('no EGL display')"],
    )
    works, reason = render3d.probe()
    assert not works and "exited with code 1: no EGL display" in reason


def test_renders_switched_off(good_run: Path) -> None:
    paths = write_report(good_run, renders=False)
    html = paths.html.read_text(encoding="utf-8")
    assert "3-D renders were switched off" in html
    assert set(paths.renders_missing) == {"epsf_3d", "distortion_3d"}
