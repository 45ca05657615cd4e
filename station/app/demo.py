"""`station demo`: the main job on both shipped simulated benches, the sky check of the He
calibration, and an index page of the reports."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from procedures.registry import BUILT_IN, FULL_RUN_ORDER
from station.app.bench_config import load_bench_config
from station.app.presets import DEMO, DEMO_SKY_FRAMES, QUICK, QUICK_SKY_FRAMES, full_run_overrides
from station.app.runner import run_full, write_report_safely
from station.configs import shipped_config
from station.errors import RunFileError
from station.files import atomic_write_text, dumps

log = logging.getLogger(__name__)


def run_demo_sky_check(out_dir: Path, calibration_dir: Path, frames: int = DEMO_SKY_FRAMES) -> Path:
    """The demo's sky check: `frames` sky frames of the He bench at magnitude 6.5 (`station sim
    sky`), checked against the demo's He calibration (`station sky --truth`). Frames and run
    already complete in `out_dir` are kept (a re-run of the demo resumes)."""
    from station.app.sky_check import run_sky
    from station.app.sky_frames import write_sky_frames

    config_file = shipped_config("sim-he2011")
    frames_dir = out_dir / "sky-frames-he2011"
    truth_file = frames_dir / "truth.json"
    try:
        complete = json.loads(truth_file.read_text(encoding="utf-8")).get("complete") is True
    except (OSError, ValueError):
        complete = False
    if not complete:
        if frames_dir.exists():
            raise RunFileError(
                f"{frames_dir}: an earlier demo stopped while rendering sky frames; move the "
                "folder away (nothing the station wrote is deleted) and run the demo again"
            )
        write_sky_frames(
            load_bench_config(config_file), frames, frames_dir, config_file=str(config_file)
        )
    sky_dir = out_dir / "sim-he2011-sky"
    if not (sky_dir / "results.json").is_file():
        if sky_dir.exists():
            raise RunFileError(
                f"{sky_dir}: an earlier demo sky check did not finish; move the folder away "
                "(it is kept as evidence) and run the demo again"
            )
        outcome = run_sky(frames_dir, calibration_dir, sky_dir, truth=truth_file)
        if outcome.analysis_error:
            log.warning("demo sky check: analysis failed: %s", outcome.analysis_error)
        # the calibration's certificate lists the sky checks beside it: written again now
        write_report_safely(calibration_dir.parent)
    return sky_dir


def run_demo(out_dir: Path, progress_mode: str = "auto", quick: bool = False) -> Path:
    """The main job on both shipped simulated benches, and an index page of the reports.

    The S-curve runs a reduced phase scan (preset `DEMO`); the He calibration is then checked
    on sky frames (`run_demo_sky_check`). `quick`: every procedure on the test presets' reduced
    scans (`QUICK`) and `QUICK_SKY_FRAMES` sky frames, in well under a minute."""
    from station.report import write_index

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    reports = []
    timings = {}
    for config_name in ("sim-cao2019", "sim-he2011"):
        config = load_bench_config(shipped_config(config_name))
        target = out_dir / config_name
        started = time.monotonic()
        order = FULL_RUN_ORDER[config.bench.mount]
        parent = run_full(
            config,
            out_dir,
            name=config_name,
            resume_dir=target if target.exists() else None,
            progress_mode=progress_mode,
            overrides=full_run_overrides(QUICK if quick else DEMO, order),
        )
        timings[config_name] = time.monotonic() - started
        reports.append(parent / "report" / "index.html")
    started = time.monotonic()
    sky_frames = QUICK_SKY_FRAMES if quick else DEMO_SKY_FRAMES
    run_demo_sky_check(out_dir, out_dir / "sim-he2011" / "02-distortion", sky_frames)
    timings["sky-he2011"] = time.monotonic() - started
    index = write_index(reports, out_dir / "index.html", procedures=BUILT_IN)
    atomic_write_text(out_dir / "demo.json", dumps({"wall_time_s": timings}, indent=2))
    return Path(index)
