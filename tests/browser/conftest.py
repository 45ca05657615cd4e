"""Reports of reduced simulated runs, opened in Debian's headless Chromium (Selenium).

Four runs, made once a session: a reference-psf + S-curve full run (detector bench), a
distortion run (sensor bench), a run that failed (the camera stops answering at step 4) and a
run that was aborted (SIGTERM at step 4). Each gets its HTML report and its PDF.

Chromium is required: under CI (``CI`` set) a missing browser fails the tests, elsewhere it
skips them (`apt-get install chromium chromium-driver poppler-utils`).
"""

from __future__ import annotations

import os
import shutil
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import CliRunner

from procedures.registry import BUILT_IN
from station.app import runner
from station.app.cli import main
from station.app.presets import cli_args, preset
from station.config import load_config
from station.errors import DeviceTimeout, RunFileError
from station.report import write_report
from station.report.pdf import browser_missing, chromium, write_report_pdfs
from station.runfile import Run

REPO = Path(__file__).resolve().parents[2]
CAO = REPO / "station" / "configs" / "sim-cao2019.toml"
HE = REPO / "station" / "configs" / "sim-he2011.toml"
POPPLER = ("pdfinfo", "pdftotext", "pdffonts")


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def require_browser() -> None:
    """Skip (fail under CI) when Chromium, its driver or poppler-utils is absent."""
    missing = browser_missing()
    tools = [tool for tool in POPPLER if shutil.which(tool) is None]
    if tools:
        missing = (missing + "; " if missing else "") + (
            f"{', '.join(tools)} missing: apt-get install poppler-utils"
        )
    if missing is None:
        return
    if in_ci():
        pytest.fail(f"browser tests cannot run under CI: {missing}", pytrace=False)
    pytest.skip(f"browser tests need Chromium: {missing}")


def station(*args: str | Path):
    """`station ARGS...` in-process (click's CliRunner); bugs propagate."""
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@dataclass(frozen=True)
class Report:
    """One run's report: its run directory, the HTML page and the PDF."""

    name: str
    run_dir: Path

    @property
    def html(self) -> Path:
        return self.run_dir / "report" / "index.html"

    @property
    def pdf(self) -> Path:
        return self.run_dir / "report" / "report.pdf"


@contextmanager
def _camera_breaks_at(step: int, breaks: Callable[[], None]) -> Iterator[None]:
    """Benches opened inside call `breaks()` when the camera's `step`-th grab starts."""
    real_open = runner.open_bench

    @contextmanager
    def open_bench(config, *args, **kwargs):
        with real_open(config, *args, **kwargs) as bench:
            grab, count = bench.camera.grab, [0]

            def breaking_grab(n_frames):
                count[0] += 1
                if count[0] == step:
                    breaks()
                return grab(n_frames)

            bench.camera.grab = breaking_grab
            yield bench

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runner, "open_bench", open_bench)
        yield


def _camera_timeout() -> None:
    raise DeviceTimeout("camera", "no frame within 2.0 s (the test's camera stopped answering)")


def _sigterm() -> None:
    # the engine's abort guard handles SIGTERM during a run; without it pytest would die
    assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None), "no abort guard"
    signal.raise_signal(signal.SIGTERM)


def _broken_run(out: Path, name: str, breaks: Callable[[], None], status: str) -> Path:
    """A reduced reference-psf run whose camera breaks at its 4th step; it ends `status`."""
    config = load_config(CAO)
    params = preset("reference-psf", "tiny")
    with _camera_breaks_at(4, breaks), pytest.raises(RunFileError, match=f"ended {status}"):
        runner.run_single(
            "reference-psf", config, out, params, name=name, progress_mode="quiet", report=False
        )
    run = Run.open(out / name)
    assert run.status() == status and run.n_steps == 3
    return run.path


@pytest.fixture(scope="session")
def reports(tmp_path_factory) -> dict[str, Report]:
    """The four reports (HTML + PDF), by name: scurve, distortion, failed, aborted."""
    require_browser()
    out = tmp_path_factory.mktemp("browser-runs")
    result = station(
        "run", "full", "--config", CAO, "--out", out, "--name", "scurve",
        "-p", "frames_per_position=2", "-p", "dark_frames=2",
        "-p", "reference.frames_per_position=2", "-p", "scurve.step_px=0.5",
        "-p", "scurve.scan=grid",
        "--progress", "quiet", "--no-report",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    result = station(
        "run", "distortion", "--config", HE, "--out", out, "--name", "distortion",
        *cli_args(preset("distortion", "grid7")), "--progress", "quiet", "--no-report",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    failed = _broken_run(out, "failed", _camera_timeout, "failed")
    aborted = _broken_run(out, "aborted", _sigterm, "aborted")

    write_report(out / "scurve", procedures=BUILT_IN)  # with its 3-D render
    for run_dir in (out / "distortion", aborted):
        write_report(run_dir, procedures=BUILT_IN, renders=False)
    write_report_pdfs([out / "scurve", out / "distortion", aborted])
    # the failed run goes through the command an operator types
    result = station("report", failed, "--pdf")
    assert result.exit_code == 0, result.output
    assert f"pdf: {failed / 'report' / 'report.pdf'}" in result.output
    # the report and its PDF are recorded in the run's checksum index like every station file
    verified = station("verify", failed)
    assert verified.exit_code == 0, verified.output
    return {
        "scurve": Report("scurve", out / "scurve"),
        "distortion": Report("distortion", out / "distortion"),
        "failed": Report("failed", failed),
        "aborted": Report("aborted", aborted),
    }


@pytest.fixture(scope="session")
def browser(reports) -> Iterator:
    """One headless Chromium for the session (its viewport is set by each test)."""
    with chromium() as driver:
        yield driver


REPORT_NAMES = ("scurve", "distortion", "failed", "aborted")
