"""The simulated bench seen through a real vendor SDK: pylon's camera emulator.

`EmulatedPylonCamera` implements `station.devices.Camera` for a bench with the simulated stage
and collimator and ``camera.backend = "pylon"``. For every frame the simulated camera renders
(`sim_backend.camera.SimCamera`, same world, same keyed noise), the frame is written as a
16-bit TIFF into a private folder, placed at its window on the sensor, and pylon's emulator
serves it (``TestImageSelector = Off``, ``ImageFileMode = On``, ``ImageFilename`` = that file);
the station grabs it through pypylon with the camera's own window (OffsetX/Y, Width/Height)
in ``Mono16``. So the frames are bit-exact the in-process simulated ones, and the run goes
through the SDK's open, format, exposure, window and grab paths.

Conventions: timestamps are the simulator clock's (the bench clock of a simulated bench);
metadata holds the simulator's truth plus the pylon camera's metadata. Gain is the simulator's
only: the emulator's ``Gain`` stays at 0 dB so that it cannot alter the rendered counts.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from drivers.camera_pylon import PylonCamera
from sim_backend.camera import SimCamera
from station.devices import FrameStack, Roi
from station.errors import DeviceError

EMULATOR_CLASS = "BaslerCamEmu"
EMULATOR_SERIAL = "0815-0000"  # the first emulated camera; used when the config chooses none


class EmulatedPylonCamera:
    """Simulated frames served by pylon's emulator, grabbed through pypylon (module docstring)."""

    def __init__(self, sim: SimCamera, pylon: PylonCamera) -> None:
        if pylon.requested_format != "Mono16":
            raise ValueError("the emulated pylon camera grabs Mono16 (bit-exact 16-bit frames)")
        self.sim = sim
        self.pylon = pylon
        self.name = sim.name
        self.width_px = sim.width_px
        self.height_px = sim.height_px
        self.bit_depth = sim.bit_depth
        self._folder: Path | None = None

    def connect(self) -> None:
        """Open pylon's emulator (``PYLON_CAMEMU`` defaults to 1 here) and point it at a folder."""
        os.environ.setdefault("PYLON_CAMEMU", "1")
        self.pylon.connect()
        if self.pylon.device_class != EMULATOR_CLASS:
            label = self.pylon.label
            self.pylon.close()
            raise DeviceError(
                "camera",
                f"{label} is a real camera, but the simulated bench shows its star only in "
                "pylon's camera emulator: set PYLON_CAMEMU=1 before starting the station and "
                f"camera.serial to an emulator's ({EMULATOR_SERIAL})",
            )
        if self.pylon.width_px < self.width_px or self.pylon.height_px < self.height_px:
            self.pylon.close()
            raise DeviceError(
                "camera",
                f"pylon's emulator is {self.pylon.width_px}x{self.pylon.height_px} px, smaller "
                f"than the simulated {self.width_px}x{self.height_px} sensor: use a smaller sensor",
            )
        self._folder = Path(tempfile.mkdtemp(prefix="station-pylon-emulator-"))
        self.pylon.set_feature("TestImageSelector", "Off")
        self.pylon.set_feature("ImageFileMode", "On")
        self.pylon.set_feature("ImageFilename", str(self._folder / "frame.tiff"))
        self.sim.connect()
        self.pylon.set_roi(self.sim.roi())

    def close(self) -> None:
        self.sim.close()
        self.pylon.close()
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None

    def identify(self) -> str:
        return f"{self.pylon.identify()} showing the {self.sim.identify()}"

    def temperature_c(self) -> float | None:
        return self.pylon.temperature_c()

    def set_exposure_ms(self, exposure_ms: float) -> None:
        self.sim.set_exposure_ms(exposure_ms)
        self.pylon.set_exposure_ms(exposure_ms)

    def exposure_ms(self) -> float:
        return self.pylon.exposure_ms()

    def set_gain(self, gain: float) -> None:
        self.sim.set_gain(gain)

    def set_roi(self, roi: Roi | None) -> None:
        self.sim.set_roi(roi)
        self.pylon.set_roi(self.sim.roi())

    def roi(self) -> Roi:
        return self.pylon.roi()

    def grab(self, n_frames: int) -> FrameStack:
        """Render `n_frames`, serve each through the emulator, grab it through pypylon."""
        if self._folder is None:
            raise DeviceError("camera", "not connected: call connect() first")
        rendered = self.sim.grab(n_frames)
        roi = rendered.roi
        canvas = np.zeros((roi.row0 + roi.height, roi.col0 + roi.width), dtype=np.uint16)
        frames = np.empty_like(rendered.frames)
        path = self._folder / "frame.tiff"
        ticks: list[int] = []
        numbers: list[int] = []
        for k in range(n_frames):
            canvas[roi.row0 :, roi.col0 :] = rendered.frames[k]
            if not cv2.imwrite(str(path), canvas):
                raise DeviceError("camera", f"cannot write the emulator's image {path}")
            stack = self.pylon.grab(1)
            frames[k] = stack.frames[0]
            ticks += stack.metadata["camera_timestamp_ticks"]
            numbers += stack.metadata["camera_frame_numbers"]
        metadata = {
            **rendered.metadata,
            **stack.metadata,
            "camera_timestamp_ticks": ticks,
            "camera_frame_numbers": numbers,
            "image_source": "simulated camera",
        }
        window = self.pylon.roi()
        return FrameStack(frames, rendered.timestamps_s, window, metadata)
