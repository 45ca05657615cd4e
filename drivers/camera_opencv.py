"""Camera over OpenCV `cv2.VideoCapture`, delivering raw 16-bit mono frames only.

The capture is asked for unconverted frames (``CAP_PROP_CONVERT_RGB = 0``,
``CAP_PROP_FORMAT = -1``). Accepted frames:
- ``uint16`` arrays ``[rows, cols]`` (or ``[rows, cols, 1]``);
- raw byte buffers of a 16-bit format (``uint8`` holding ``2 * rows * cols`` bytes, as V4L2
  gives for Y16), read as little-endian ``uint16``.
Anything else, in particular 8-bit BGR that a backend converted silently, is refused with
a `ProtocolError` that says what to do: the centroid analysis needs the raw counts.

The region of interest is applied in software (OpenCV has no portable ROI control);
timestamps are wall-clock seconds (``time.time()``) taken when each frame is returned.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from station.devices import FrameStack, Roi, check_exposure_ms, check_window
from station.errors import DeviceError, DeviceNotConnected, DeviceTimeout, ProtocolError

DEVICE = "camera"


def _open_capture(index: int, api_preference: int) -> Any:
    """A `cv2.VideoCapture` on device `index`, OpenCV's own warnings silenced."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(index, api_preference)
    finally:
        cv2.utils.logging.setLogLevel(level)


class OpenCvCamera:
    """A camera behind `cv2.VideoCapture` (implements `station.devices.Camera`).

    `exposure_unit_ms` converts milliseconds to the backend's ``CAP_PROP_EXPOSURE`` unit
    (V4L2: 0.1 ms). `capture_factory(index, api_preference)` builds the capture object
    (tests inject a fake one). `bit_depth` is the number of significant bits per pixel.
    """

    def __init__(
        self,
        index: int = 0,
        *,
        name: str = "camera",
        api_preference: int = cv2.CAP_ANY,
        bit_depth: int = 16,
        exposure_unit_ms: float = 0.1,
        capture_factory: Callable[[int, int], Any] | None = None,
    ) -> None:
        self.name = name
        self.index = index
        self.api_preference = api_preference
        self.bit_depth = bit_depth
        self.exposure_unit_ms = float(exposure_unit_ms)
        self.width_px = 0
        self.height_px = 0
        self._factory = capture_factory or _open_capture
        self._cap: Any = None
        self._roi: Roi | None = None
        self._exposure_ms = float("nan")
        self._gain = float("nan")

    # ---------------------------------------------------------------- lifecycle
    def connect(self) -> None:
        """Open the device, ask for raw frames and check one frame is 16-bit mono."""
        cap = self._factory(self.index, self.api_preference)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise DeviceError(
                DEVICE,
                f"no camera at OpenCV index {self.index}: check the cable and power, that no "
                "other program holds the camera, and the index in the config",
            )
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        cap.set(cv2.CAP_PROP_FORMAT, -1)
        self._cap = cap
        try:
            frame = self._read_frame()
        except DeviceError:
            self.close()
            raise
        self.height_px, self.width_px = frame.shape
        self._roi = None

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def identify(self) -> str:
        cap = self._require()
        backend = cap.getBackendName() if hasattr(cap, "getBackendName") else "unknown backend"
        return f"OpenCV camera {self.index} ({backend}), {self.width_px}x{self.height_px} px"

    # ---------------------------------------------------------------- settings
    def set_exposure_ms(self, exposure_ms: float) -> None:
        exposure_ms = check_exposure_ms(exposure_ms)
        self._set(cv2.CAP_PROP_EXPOSURE, exposure_ms / self.exposure_unit_ms, "exposure")
        self._exposure_ms = exposure_ms

    def exposure_ms(self) -> float:
        """Exposure read back from the device (ms), else the last one set (NaN if never)."""
        value = float(self._require().get(cv2.CAP_PROP_EXPOSURE))
        return value * self.exposure_unit_ms if value > 0 else self._exposure_ms

    def set_gain(self, gain: float) -> None:
        self._set(cv2.CAP_PROP_GAIN, gain, "gain")
        self._gain = float(gain)

    def set_roi(self, roi: Roi | None) -> None:
        """Crop to `roi` in software (None: the full sensor)."""
        self._require()
        if roi is not None:
            check_window(roi, self.width_px, self.height_px, self.name)
        self._roi = roi

    def roi(self) -> Roi:
        return self._roi or Roi(0, 0, self.width_px, self.height_px)

    # ---------------------------------------------------------------- frames
    def grab(self, n_frames: int) -> FrameStack:
        """The next `n_frames` frames, ``uint16 [n, rows, cols]`` of the current ROI."""
        if n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        self._require()
        roi = self.roi()
        frames = np.empty((n_frames, roi.height, roi.width), dtype=np.uint16)
        stamps = np.empty(n_frames)
        for i in range(n_frames):
            frame = self._read_frame()
            stamps[i] = time.time()
            if frame.shape != (self.height_px, self.width_px):
                raise ProtocolError(
                    DEVICE,
                    f"frame size changed to {frame.shape[1]}x{frame.shape[0]} px from "
                    f"{self.width_px}x{self.height_px}: reconnect the camera",
                )
            frames[i] = frame[roi.row0 : roi.row0 + roi.height, roi.col0 : roi.col0 + roi.width]
        metadata = {
            "exposure_ms": self._exposure_ms,
            "gain": self._gain,
            "camera_index": self.index,
            "software_roi": True,
        }
        return FrameStack(frames=frames, timestamps_s=stamps, roi=roi, metadata=metadata)

    def _require(self) -> Any:
        if self._cap is None:
            raise DeviceNotConnected(DEVICE, "the camera is not open: call connect() first")
        return self._cap

    def _set(self, prop: int, value: float, what: str) -> None:
        if not self._require().set(prop, value):
            raise DeviceError(
                DEVICE,
                f"the OpenCV backend refused {what} = {value:g}: this camera or backend does "
                f"not expose {what} control; set it with the vendor tool or use another backend",
            )

    def _read_frame(self) -> np.ndarray:
        ok, frame = self._require().read()
        if not ok or frame is None:
            raise DeviceTimeout(
                DEVICE,
                f"camera {self.index} delivered no frame: check the trigger mode, the cable "
                "and that the camera is streaming",
            )
        return self._as_mono16(np.asarray(frame))

    def _as_mono16(self, frame: np.ndarray) -> np.ndarray:
        """A raw frame as ``uint16 [rows, cols]``, or `ProtocolError` for converted data."""
        if frame.ndim == 3 and frame.shape[2] == 1:
            frame = frame[:, :, 0]
        if frame.dtype == np.uint16 and frame.ndim == 2:
            return frame
        if frame.dtype == np.uint8 and frame.ndim <= 2:
            width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            if width > 0 and height > 0 and frame.size == 2 * width * height:
                return np.ascontiguousarray(frame).reshape(-1).view("<u2").reshape(height, width)
        channels = frame.shape[2] if frame.ndim == 3 else 1
        raise ProtocolError(
            DEVICE,
            f"camera {self.index} delivered {frame.dtype} frames with {channels} channel(s) "
            f"{frame.shape}, not raw 16-bit mono: the backend converted the data (8-bit RGB "
            "loses the counts the centroids need). Use a backend that gives raw 16-bit mono "
            "(V4L2 with the Y16 pixel format, GStreamer with GRAY16_LE, or the vendor SDK), "
            "or record 16-bit TIFF/FITS frames and replay them with FrameFileCamera",
        )
