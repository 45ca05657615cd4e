"""Small typed interfaces of the bench devices.

Procedures and the bench only ever see these Protocols; a real driver and a
simulated device implement the same one, so a procedure cannot tell which it drives.

Conventions
- Stage axes are named ``"X", "Y", "Z"`` (mm) and ``"U", "V", "W"`` (deg, rotations
  about X, Y, Z). Poses are ``dict[str, float]`` holding any subset of the axes.
- Collimator intensity is a fraction of full output in [0, 1].
- Frames are ``uint16`` arrays ``[frame, row, col]``; the region of interest says where
  the window sits on the full sensor (``col0, row0`` of its top-left pixel).
- Timestamps are seconds on the bench clock (wall clock for real devices, the
  simulator clock for simulated ones).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np

from station.errors import WindowOutsideSensor

STAGE_AXES: tuple[str, ...] = ("X", "Y", "Z", "U", "V", "W")
LINEAR_AXES: tuple[str, ...] = ("X", "Y", "Z")
ROTARY_AXES: tuple[str, ...] = ("U", "V", "W")


class DeviceLink:
    """Base of a driver used as a context manager: ``with Driver(...) as device:`` opens the
    link on entry (`connect`) and closes it on exit (`close`), however the block ends."""

    def connect(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


@runtime_checkable
class Stage(Protocol):
    """A six-axis stage (hexapod). Linear axes in mm, rotary axes in degrees."""

    name: str

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def identify(self) -> str: ...
    def reference(self, timeout_s: float = 60.0) -> None:
        """Home all axes (GCS ``FRF``) and wait until referenced."""

    def is_referenced(self) -> bool: ...
    def set_servo(self, on: bool) -> None: ...
    def move_absolute(self, target: Mapping[str, float]) -> None:
        """Start a move of the named axes to absolute positions; returns at once."""

    def move_relative(self, delta: Mapping[str, float]) -> None: ...
    def wait_on_target(self, timeout_s: float) -> None:
        """Block until every axis is on target; `DeviceTimeout` after `timeout_s`."""

    def position(self) -> dict[str, float]: ...
    def velocity(self) -> float:
        """Current move velocity (mm/s for linear, deg/s for rotary axes)."""

    def set_velocity(self, velocity: float) -> None: ...
    def soft_limits(self) -> dict[str, tuple[float, float]]: ...
    def halt(self) -> None:
        """Stop all motion now (GCS ``HLT``)."""

    def safe_state(self) -> None:
        """Stop motion; never raises for a dead link (logs instead)."""


@dataclass(frozen=True)
class CollimatorStatus:
    """Read-back state of the collimator light source."""

    ready: bool
    warming_up: bool
    lamp_fault: bool
    over_temperature: bool
    shutter_open: bool
    intensity: float  # fraction of full output, read back
    temperature_c: float
    lamp_hours: float


@runtime_checkable
class Collimator(Protocol):
    """The collimator's light source and shutter."""

    name: str

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def identify(self) -> str: ...
    def set_intensity(self, fraction: float) -> None: ...
    def intensity(self) -> float: ...
    def open_shutter(self) -> None: ...
    def close_shutter(self) -> None: ...
    def status(self) -> CollimatorStatus: ...
    def wait_ready(self, timeout_s: float) -> None:
        """Block until the lamp is warm and the intensity settled."""

    def safe_state(self) -> None:
        """Close the shutter; never raises for a dead link (logs instead)."""


@dataclass(frozen=True)
class Roi:
    """Region of interest on the full sensor: top-left pixel and size, in pixels."""

    col0: int
    row0: int
    width: int
    height: int

    def contains(self, x_px: float, y_px: float, margin_px: float = 0.0) -> bool:
        return (
            self.col0 - 0.5 + margin_px <= x_px <= self.col0 + self.width - 0.5 - margin_px
            and self.row0 - 0.5 + margin_px <= y_px <= self.row0 + self.height - 0.5 - margin_px
        )


def check_exposure_ms(exposure_ms: float) -> float:
    """The one exposure check of every camera: `exposure_ms` (ms) as a float; `ValueError`
    unless it is > 0."""
    if not exposure_ms > 0:
        raise ValueError(f"exposure must be > 0 ms, got {exposure_ms}")
    return float(exposure_ms)


def check_window(roi: Roi, sensor_width_px: int, sensor_height_px: int, camera_name: str) -> None:
    """The one window check of every camera: `WindowOutsideSensor` (naming `camera_name`)
    unless `roi` has at least one pixel and lies inside the sensor of the given size (pixels)."""
    if (
        roi.width > 0
        and roi.height > 0
        and roi.col0 >= 0
        and roi.row0 >= 0
        and roi.col0 + roi.width <= sensor_width_px
        and roi.row0 + roi.height <= sensor_height_px
    ):
        return
    raise WindowOutsideSensor(
        camera_name,
        f"window {roi} is not inside the {sensor_width_px}x{sensor_height_px} px sensor: use "
        f"col0, row0 >= 0, width, height >= 1, col0 + width <= {sensor_width_px} and "
        f"row0 + height <= {sensor_height_px} (or no window, None, for the full sensor)",
    )


@dataclass
class FrameStack:
    """N frames grabbed in one go.

    `frames` is ``uint16 [n, rows, cols]``; `timestamps_s` has one entry per frame;
    `roi` places the window on the sensor; `metadata` holds exposure, gain and
    whatever the backend knows (sensor temperature, frame counter...).
    """

    frames: np.ndarray
    timestamps_s: np.ndarray
    roi: Roi
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def mean(self) -> np.ndarray:
        """Average frame, float64 ADU."""
        return self.frames.astype(np.float64).mean(axis=0)


@runtime_checkable
class Camera(Protocol):
    """A camera that delivers 16-bit frames from a region of interest."""

    name: str
    width_px: int
    height_px: int
    bit_depth: int

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def identify(self) -> str: ...
    def set_exposure_ms(self, exposure_ms: float) -> None: ...
    def exposure_ms(self) -> float: ...
    def set_gain(self, gain: float) -> None: ...
    def set_roi(self, roi: Roi | None) -> None:
        """Read out only `roi` (None: the full sensor)."""

    def roi(self) -> Roi: ...
    def grab(self, n_frames: int) -> FrameStack: ...
