"""`station sim sky`: simulated night-sky frames of real star fields, written one at a time.

The frames come from `sim_backend.sky` (catalog -> places -> pixels -> frame); this module
checks the request, writes each frame as soon as it is made and then drops it, and records the
truth. The layout (docs/config.md, "Sky frames") is the contract `station sky` reads:

    DIR/sky/000000.fits ...    sky frames (or .npy with [sim.sky] format = "npy")
    DIR/dark/000000.fits ...   dark frames, same exposure, shutter closed
    DIR/frames.csv             file,role,time_utc,exposure_ms (one row per frame, as written)
    DIR/truth.json             attitudes and star lists (for scoring only)

FITS frames are lossless tile-compressed integer images (astropy `CompImageHDU`, RICE_1) with
DATE-OBS (start of the exposure, UTC), DATE-AVG (mid-exposure, UTC: `time_utc`) and EXPTIME (s).
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from sim_backend.sky import (
    SkyFrame,
    SkySettings,
    SkySimulator,
    bundled_catalog,
    iso_utc,
    quaternion_from_matrix,
    ra_dec_deg,
)
from sim_backend.world import SimWorld
from station.config import BenchConfig, SimSky
from station.errors import ConfigError
from station.files import atomic_write_text, dumps, fsync_dir

# `aberration` (true/false, sky rows): whether the stars were rendered at apparent places; real
# frames have no such column and `station sky` always corrects their aberration (issue 21, B.4)
CSV_COLUMNS = ("file", "role", "time_utc", "exposure_ms", "aberration")
CONVENTIONS = {
    "pixels": "pixel (col=i, row=j) has its centre at x = i, y = j; arrays [row, col]",
    "quaternion": "[w, x, y, z], scalar first, w >= 0, of the rotation matrix beside it "
    "(v' = q v q*)",
    "rotation_matrix": "ICRS -> camera frame: v_camera = R @ v_icrs; the same as quaternion_wxyz",
    "camera_frame": "+x along columns, +y along rows, +z the boresight (OpenCV and tetra3rs); "
    "R_icrs_to_camera = diag(-1, -1, 1) @ R_icrs_to_sensor",
    "sensor_frame": "the simulator's (He et al. eq. 1): boresight +Z, x_mm = -f s_x / s_z",
    "platform_frame": "the sensor's mechanical reference, the frame of the calibration's "
    "direction map: v_platform = M @ v_sensor with M the mounting misalignment "
    "(sim.geometry.mounting_misalignment_deg); R_icrs_to_sensor = M.T @ R_icrs_to_platform",
    "attitude": "R_icrs_to_platform uniform on SO(3) (boresight uniform on the sphere, roll "
    "uniform), keyed by (seed, frame number)",
    "places": "ra_deg, dec_deg: ICRS catalog place at the frame's epoch (proper motion applied "
    "where the catalog has it); apparent_ra_deg, apparent_dec_deg: the place rendered, the "
    "GCRS apparent place (annual aberration, light deflection) with aberration, else the same",
    "time_utc": "mid-exposure, UTC",
    "flux_e": "electrons in the spot: zero_point_e_per_s * 10^(-0.4 G) * exposure_s",
    "complete": "false if the run stopped early: the frames listed are those on disk",
    "saturated": "the star's peak expected pixel (spot + background + dark) reaches the full "
    "well or the ADC's top",
}


@dataclass(frozen=True)
class SkyOutcome:
    """What `write_sky_frames` wrote: the folder, counts and the median number of stars per
    sky frame within the magnitude limit (on the array)."""

    out_dir: Path
    n_sky: int
    n_dark: int
    median_stars_within_limit: float
    seconds_per_frame: float


def sky_settings(
    config: BenchConfig,
    *,
    mag: float | None = None,
    seed: int | None = None,
    exposure_ms: float | None = None,
) -> tuple[SkySettings, SimSky]:
    """The `SkySettings` of a simulated config's ``[sim.sky]`` with the command-line overrides
    (`mag` the magnitude limit, `seed`, `exposure_ms`); `ConfigError` on a bad value."""
    if config.sim is None:
        raise ConfigError(["sim: `sim sky` needs a simulated bench ([sim] section)"], "sim sky")
    if config.bench.mount != "sensor":
        raise ConfigError(
            [
                f"bench.mount: sky frames need a sensor-mount bench, this one is "
                f"{config.bench.mount!r} (a bare detector behind a fixed lens never sees the sky)"
            ],
            "sim sky",
            'Use a config with [bench] mount = "sensor" (e.g. --config sim-sky-small).',
        )
    sky = config.sim.sky or SimSky()
    problems = []
    if mag is not None and not (math.isfinite(mag) and -2.0 <= mag <= 12.0):
        problems.append(f"--mag: must be a G magnitude in [-2, 12], got {mag}")
    if exposure_ms is not None and not (math.isfinite(exposure_ms) and exposure_ms > 0):
        problems.append(f"--exposure-ms: must be > 0, got {exposure_ms}")
    if seed is not None and not 0 <= seed < 2**63:
        problems.append(f"--seed: must be in [0, 2^63), got {seed}")
    if problems:
        raise ConfigError(problems, "sim sky")
    settings = SkySettings(
        zero_point_e_per_s=sky.zero_point_e_per_s,
        background_e_per_s_per_px=sky.background_e_per_s_per_px,
        exposure_ms=sky.exposure_ms if exposure_ms is None else float(exposure_ms),
        mag_limit=sky.mag_limit if mag is None else float(mag),
        faint_margin_mag=sky.faint_margin_mag,
        time_start_utc=datetime.fromisoformat(sky.time_start_utc),
        time_end_utc=datetime.fromisoformat(sky.time_end_utc),
        aberration=sky.aberration,
        seed=config.sim.seed if seed is None else int(seed),
    )
    return settings, sky


def write_sky_frames(
    config: BenchConfig,
    n_images: int,
    out_dir: str | Path,
    *,
    mag: float | None = None,
    seed: int | None = None,
    exposure_ms: float | None = None,
    config_file: str | None = None,
    on_frame: Callable[[SkyFrame, str], None] | None = None,
) -> SkyOutcome:
    """Write `n_images` sky frames and ``[sim.sky] dark_frames`` dark frames of the simulated
    sensor-mount bench `config` into `out_dir` (a new or empty folder), one at a time, with
    frames.csv and truth.json. `on_frame(frame, file)` is called after each frame is on disk."""
    if int(n_images) != n_images or n_images < 1:
        raise ConfigError([f"--images: must be an integer >= 1, got {n_images}"], "sim sky")
    settings, sky = sky_settings(config, mag=mag, seed=seed, exposure_ms=exposure_ms)
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(
            [f"--out: {out} exists and is not an empty folder"],
            "sim sky",
            "Give a new folder (existing frames are never overwritten).",
        )
    world = SimWorld(config)
    catalog = bundled_catalog(settings.render_mag)
    simulator = SkySimulator(world, settings, catalog)
    for sub in ("sky", "dark"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    suffix = ".npy" if sky.format == "npy" else ".fits"
    truth_frames: list[dict] = []
    counts: list[int] = []
    truth = {
        "format": "station sim sky truth, version 1",
        "complete": False,
        "conventions": CONVENTIONS,
        "config_file": config_file,
        "config_hash": config.hash(),
        "seed": settings.seed,
        "settings": {
            "zero_point_e_per_s": settings.zero_point_e_per_s,
            "background_e_per_s_per_px": settings.background_e_per_s_per_px,
            "exposure_ms": settings.exposure_ms,
            "mag_limit": settings.mag_limit,
            "faint_margin_mag": settings.faint_margin_mag,
            "time_start_utc": iso_utc(settings.time_start_utc),
            "time_end_utc": iso_utc(settings.time_end_utc),
            "aberration": settings.aberration,
            "format": sky.format,
            "dark_frames": sky.dark_frames,
        },
        "catalog": catalog.describe(),
        "camera": world.truth(),
        "frames": truth_frames,
    }
    started = time.perf_counter()
    sky_seconds = math.nan
    try:
        with open(out / "frames.csv", "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(CSV_COLUMNS)
            for frame in simulator.sky_frames(int(n_images)):
                name = f"sky/{frame.number:06d}{suffix}"
                _write_frame(out / name, frame, settings.aberration)
                writer.writerow([name, "sky", iso_utc(frame.time_utc), f"{frame.exposure_ms:g}",
                                 str(settings.aberration).lower()])  # fmt: skip
                handle.flush()
                record = _frame_truth(frame, name, settings.mag_limit)
                counts.append(record["stars_within_limit"])
                truth_frames.append(record)
                if on_frame is not None:
                    on_frame(frame, name)
                del frame
            sky_seconds = time.perf_counter() - started
            for frame in simulator.dark_frames(sky.dark_frames):
                name = f"dark/{frame.number:06d}{suffix}"
                _write_frame(out / name, frame)
                writer.writerow(
                    [name, "dark", iso_utc(frame.time_utc), f"{frame.exposure_ms:g}", ""]
                )
                handle.flush()
                if on_frame is not None:
                    on_frame(frame, name)
            os.fsync(handle.fileno())
        truth["complete"] = True
    finally:  # the truth of every frame on disk, however the run ends
        atomic_write_text(out / "truth.json", dumps(truth, indent=1))
        fsync_dir(out)
    return SkyOutcome(
        out_dir=out,
        n_sky=int(n_images),
        n_dark=sky.dark_frames,
        median_stars_within_limit=float(np.median(counts)),
        seconds_per_frame=sky_seconds / int(n_images),
    )


def _frame_truth(frame: SkyFrame, name: str, mag_limit: float) -> dict:
    """truth.json's record of one sky frame."""
    stars = frame.stars
    r_camera = frame.rotation_icrs_to_camera
    boresight_ra, boresight_dec = ra_dec_deg(frame.rotation_icrs_to_sensor[2][None, :])
    within = stars.on_sensor & (stars.g_mag <= mag_limit)
    return {
        "file": name,
        "time_utc": iso_utc(frame.time_utc),
        "quaternion_wxyz": quaternion_from_matrix(r_camera).tolist(),
        "rotation_matrix": r_camera.tolist(),
        "rotation_icrs_to_sensor": frame.rotation_icrs_to_sensor.tolist(),
        "quaternion_icrs_to_sensor_wxyz": quaternion_from_matrix(
            frame.rotation_icrs_to_sensor
        ).tolist(),
        "rotation_icrs_to_platform": frame.rotation_icrs_to_platform.tolist(),
        "quaternion_icrs_to_platform_wxyz": quaternion_from_matrix(
            frame.rotation_icrs_to_platform
        ).tolist(),
        "boresight_ra_dec_deg": [float(boresight_ra[0]), float(boresight_dec[0])],
        "stars_within_limit": int(within.sum()),
        "stars_saturated": int((stars.saturated & stars.on_sensor).sum()),
        "stars": stars.records(mag_limit),
    }


def _fits_time(time_utc: datetime) -> str:
    """FITS date-time (UTC, no zone letter: TIMESYS = 'UTC'), milliseconds."""
    return iso_utc(time_utc)[:-1]


def _write_frame(path: Path, frame: SkyFrame, aberration: bool | None = None) -> None:
    """One frame to `path` (.fits: RICE_1 tile-compressed; .npy), via a temp file + rename."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    if path.suffix == ".npy":
        with open(tmp, "wb") as f:
            np.save(f, frame.image, allow_pickle=False)
    else:
        from astropy.io import fits

        start = frame.time_utc - timedelta(seconds=frame.exposure_ms * 1e-3 / 2)
        header = fits.Header()
        header["DATE-OBS"] = (_fits_time(start), "start of the exposure (UTC)")
        header["DATE-AVG"] = (_fits_time(frame.time_utc), "mid-exposure (UTC)")
        header["TIMESYS"] = ("UTC", "time scale of DATE-OBS, DATE-AVG")
        header["EXPTIME"] = (frame.exposure_ms * 1e-3, "exposure time (s)")
        header["IMAGETYP"] = ("LIGHT" if frame.role == "sky" else "DARK", "frame role")
        header["BUNIT"] = ("ADU", "")
        header["ORIGIN"] = ("station sim sky", "simulated frame")
        if aberration is not None:
            header["ABERRAT"] = (aberration, "stars rendered at apparent places (aberration)")
        hdu = fits.CompImageHDU(data=frame.image, header=header, compression_type="RICE_1")
        fits.HDUList([fits.PrimaryHDU(), hdu]).writeto(tmp)
    os.replace(tmp, path)
