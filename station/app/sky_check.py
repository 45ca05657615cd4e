"""`station sky`: a folder of sky frames + a calibration run -> a sky run directory.

The folder (written by `station sim sky`, or recorded outdoors) holds ``frames.csv`` (columns
``file, role, time_utc, exposure_ms``; role ``sky`` or ``dark``) and the frame files it names
(FITS or ``.npy``, ``uint16 [rows, cols]`` of the whole sensor). Every frame is read and checked
(readable, the calibration sensor's size) before the run directory is made; nothing in the
folder is written. The run holds one ``dark`` step (all darks) and one ``sky`` step per frame,
so `station analyze` recomputes the section from the run and the calibration run alone.

Simulated frames rendered at catalog places (no aberration) say so: a frames.csv column
``aberration`` (``false``) or the FITS keyword ``ABERRAT = F``; frames that say nothing are
real frames, whose annual aberration is always corrected (docs/results.md, "Sky check").
"""

from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.camera_files import load_frame
from procedures.sky import Sky
from procedures.sky.calibration import CALIBRATION_FILE
from procedures.steps import Acquire
from station.app.importer import finish_import, imported_bench, importing_run
from station.app.runner import write_report_safely
from station.devices import Roi
from station.errors import ConfigError, RunFileError
from station.runfile import Run, StepRecord, run_path

FRAMES_CSV = "frames.csv"
REQUIRED = ("file", "role", "time_utc", "exposure_ms")
ROLES = ("sky", "dark")
_TRUE, _FALSE = ("1", "true", "yes", "t"), ("0", "false", "no", "f")


@dataclass(frozen=True)
class SkyFrame:
    """One frames.csv row. `aberration`: the frame shows apparent places (real: True)."""

    line: int
    file: str
    path: Path
    role: str
    time_utc: str
    exposure_ms: float
    aberration: bool


@dataclass(frozen=True)
class SkyOutcome:
    run_dir: Path
    sky_frames: int
    dark_frames: int
    analysis_error: str | None


def _fits_aberration(path: Path) -> bool | None:
    """The ``ABERRAT`` keyword of a FITS frame (None: absent or not FITS)."""
    if path.suffix.lower() not in (".fits", ".fit", ".fts"):
        return None
    from astropy.io import fits

    with fits.open(path, memmap=False) as hdus:
        for hdu in hdus:
            if "ABERRAT" in hdu.header:
                return bool(hdu.header["ABERRAT"])
    return None


def read_frames_csv(frames_dir: Path) -> list[SkyFrame]:
    """The rows of ``frames_dir/frames.csv``; `RunFileError` naming the file and line."""
    path = frames_dir / FRAMES_CSV
    if not path.is_file():
        raise RunFileError(
            f"{path} not found: a sky folder needs frames.csv ({', '.join(REQUIRED)})"
        )
    try:
        with path.open(newline="", encoding="utf-8") as stream:
            reader = csv.DictReader(stream)
            header = [c.strip() for c in reader.fieldnames or []]
            missing = [c for c in REQUIRED if c not in header]
            if missing:
                raise RunFileError(f"{path} line 1: missing columns {missing}; needs {REQUIRED}")
            reader.fieldnames = header
            rows = [_row(path, frames_dir, reader.line_num, row) for row in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise RunFileError(f"{path} unreadable ({exc})") from exc
    if not any(r.role == "sky" for r in rows):
        raise RunFileError(f"{path} lists no sky frame (role sky)")
    return rows


def _row(path: Path, frames_dir: Path, line: int, row: dict[str, Any]) -> SkyFrame:
    def cell(name: str) -> str:
        return str(row.get(name) or "").strip()

    where = f"{path} line {line}"
    role = cell("role")
    if role not in ROLES:
        raise RunFileError(f"{where}: role {role!r}; use one of {ROLES}")
    try:
        exposure = float(cell("exposure_ms"))
    except ValueError:
        raise RunFileError(
            f"{where}: exposure_ms {cell('exposure_ms')!r} is not a number"
        ) from None
    time_utc = cell("time_utc")
    if role == "sky":
        from astropy.time import Time

        try:
            Time(time_utc, scale="utc")
        except ValueError:
            raise RunFileError(f"{where}: time_utc {time_utc!r} is not an ISO UTC time") from None
    name = cell("file")
    file_path = (frames_dir / name).resolve()
    flag = cell("aberration").lower()
    if flag and flag not in _TRUE + _FALSE:
        raise RunFileError(f"{where}: aberration {flag!r}; write true or false")
    aberration = flag not in _FALSE if flag else _fits_aberration(file_path)
    return SkyFrame(line, name, file_path, role, time_utc, exposure, aberration is not False)


def _check_frame(frame: SkyFrame, width: int, height: int) -> np.ndarray:
    data = load_frame(frame.path)  # RunFileError naming the file when unreadable
    if data.shape != (height, width):
        raise RunFileError(
            f"frame file {frame.path}: {data.shape[1]} x {data.shape[0]} px, but the "
            f"calibration's sensor is {width} x {height} px; use frames of the calibrated sensor"
        )
    return data


def _record(index: int, label: str, frames: np.ndarray, rows: list[SkyFrame], meta) -> StepRecord:
    roi = Roi(0, 0, frames.shape[2], frames.shape[1])
    shutter_open = rows[0].role == "sky"
    request = Acquire(label, pose=None, frames=len(frames), shutter_open=shutter_open, roi=roi,
                      exposure_ms=rows[0].exposure_ms, meta=meta).to_json()  # fmt: skip
    return StepRecord(
        index=index,
        label=label,
        meta=meta,
        pose_commanded=None,
        pose_readback={},
        frames=frames,
        timestamps_s=np.full(len(frames), np.nan),
        roi=roi,
        collimator={"shutter_open": shutter_open},
        exposure_ms=float(rows[0].exposure_ms),
        t_start_s=math.nan,
        t_end_s=math.nan,
        request={**request, "imported": True},
        camera_meta={
            "source": "sky frames",
            "files": [r.file for r in rows],
            "lines": [r.line for r in rows],
        },  # fmt: skip
    ).normalised()


def _write_steps(run: Run, log, darks, skies, width: int, height: int) -> None:
    """One ``dark`` step (every dark) and one ``sky`` step per frame, each read again, checked
    and written as it comes (one frame in memory at a time, the darks together)."""
    index = 0
    if darks:
        index += 1
        stack = np.stack([_check_frame(r, width, height) for r in darks])
        record = _record(index, "dark", stack, darks, {"role": "dark"})
        log.append("step", index=index, label="dark", pose=None, frames=len(darks))
        log.append("checkpoint", index=index, file=f"steps/{run.write_step(record).name}")
        del stack, record
    for k, row in enumerate(skies):
        index += 1
        meta = {"role": "sky", "file": row.file, "time_utc": row.time_utc,
                "aberration": row.aberration, "sky_index": k}  # fmt: skip
        frame = _check_frame(row, width, height)[None]
        record = _record(index, f"sky {k}", frame, [row], meta)
        log.append("step", index=index, label=f"sky {k}", pose=None, frames=1)
        log.append("checkpoint", index=index, file=f"steps/{run.write_step(record).name}")


def run_sky(
    frames_dir: str | Path,
    calibration: str | Path,
    out: str | Path,
    *,
    truth: str | Path | None = None,
    site: str = "",
    pressure_hpa: float = 0.0,
    temperature_c: float = 10.0,
    cache_dir: str | Path | None = None,
    report: bool = True,
) -> SkyOutcome:
    """Make sky run `out` from `frames_dir` and analyse it against `calibration` (a distortion
    run). Bad input raises `RunFileError` naming the file before anything is written."""
    frames_dir, cal_dir = Path(frames_dir), Path(calibration).resolve()
    if not (cal_dir / CALIBRATION_FILE).is_file():
        raise RunFileError(
            f"{cal_dir / CALIBRATION_FILE}: no calibration.json; pass the run directory of a "
            "finished `station run distortion`"
        )
    cal_run = Run.open(cal_dir)
    config_text = cal_run.config_text()
    config = cal_run.bench_config()
    if config.bench.mount not in Sky.mounts:
        raise ConfigError(
            [f"bench.mount: the calibration is of a {config.bench.mount!r} bench; the sky check "
             f"needs one of {Sky.mounts} (a star sensor with its lens)"],
            "station sky",
        )  # fmt: skip
    if truth is not None and not Path(truth).is_file():
        raise RunFileError(f"{truth}: truth file not found")
    proc = Sky(
        calibration=str(cal_dir),
        truth=str(Path(truth).resolve()) if truth else "",
        site=site,
        pressure_hpa=pressure_hpa,
        temperature_c=temperature_c,
        cache_dir=str(Path(cache_dir).resolve()) if cache_dir else "",
    )
    out = Path(out)
    run_dir = run_path(out.parent, out.name)
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise RunFileError(f"{run_dir} exists and is not an empty folder; choose another --out")
    rows = read_frames_csv(frames_dir)
    width, height = config.sensor.width_px, config.sensor.height_px
    for row in rows:  # every frame checked before anything is written
        _check_frame(row, width, height)
    darks = [r for r in rows if r.role == "dark"]
    skies = [r for r in rows if r.role == "sky"]
    csv_bytes = (frames_dir / FRAMES_CSV).read_bytes()
    source = {
        "frames_dir": str(frames_dir.resolve()),
        "frames_csv_sha256": hashlib.sha256(csv_bytes).hexdigest(),
        "calibration": str(cal_dir),
    }
    bench = imported_bench(
        config,
        stage="none (sky frames)",
        collimator="none (the sky)",
        camera=f"sky frames ({frames_dir.name}/{FRAMES_CSV})",
    )
    n_steps = len(skies) + (1 if darks else 0)
    with importing_run(
        run_dir, proc, bench, config, config_text, ("sky_frames", source), n_steps, "sky import"
    ) as (run, log):
        _write_steps(run, log, darks, skies, width, height)
        error = finish_import(run, proc, log, f"{len(skies)} sky frames, {len(darks)} darks")
    if report:
        write_report_safely(run_dir, Sky)
    return SkyOutcome(run_dir, len(skies), len(darks), error)
