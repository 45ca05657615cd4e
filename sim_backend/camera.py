"""The simulated camera: renders frames of the star from the simulated world.

Implements `station.devices.Camera`. Each frame is rendered at the spot's true
position at mid-exposure (stage emulator's actual pose), with the collimator's
shutter and lamp state, through the pixel response and the detector model. Only the
region of interest is rendered. Frame noise is keyed by (seed, step, frame number in
the step), so a resumed run reproduces exactly the frames of an uninterrupted one.

Each FrameStack carries the truth in `metadata["truth_x_px"]`, `["truth_y_px"]`
(one value per frame): scoring only, never used by a procedure's plan.
"""

from __future__ import annotations

import numpy as np

from sim_backend.rng import frame_rng
from sim_backend.world import SimWorld, SpotState
from station.devices import FrameStack, Roi, check_exposure_ms, check_window
from station.errors import DeviceError

READOUT_S_PER_MPIX = 0.02  # modelled readout time per million pixels
SPOT_HALF_SIZE_PX = 16  # the spot is rendered in a box of this half size around its centre


class SimCamera:
    """Camera of the simulated bench (see module docstring)."""

    def __init__(self, world: SimWorld, exposure_ms: float = 10.0, gain: float = 1.0) -> None:
        sensor = world.config.sensor
        self.world = world
        self.name = "camera"
        self.width_px = sensor.width_px
        self.height_px = sensor.height_px
        self.bit_depth = sensor.bit_depth
        self._exposure_ms = float(exposure_ms)
        self._gain = float(gain)
        self._roi = Roi(0, 0, self.width_px, self.height_px)
        self._connected = False
        self._frame_step = -1
        self._frame_counter = 0
        self._last_render: tuple[tuple, np.ndarray] | None = None

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def identify(self) -> str:
        s = self.world.config.sensor
        return f"simulated camera {s.width_px}x{s.height_px} px, {s.pixel_pitch_um} um, {s.name}"

    def set_exposure_ms(self, exposure_ms: float) -> None:
        self._exposure_ms = check_exposure_ms(exposure_ms)

    def exposure_ms(self) -> float:
        return self._exposure_ms

    def set_gain(self, gain: float) -> None:
        self._gain = float(gain)

    def set_roi(self, roi: Roi | None) -> None:
        if roi is None:
            roi = Roi(0, 0, self.width_px, self.height_px)
        check_window(roi, self.width_px, self.height_px, self.name)
        self._roi = roi

    def roi(self) -> Roi:
        return self._roi

    def grab(self, n_frames: int) -> FrameStack:
        if not self._connected:
            raise DeviceError("camera", "not connected: call connect() first")
        world = self.world
        if world.step != self._frame_step:
            self._frame_step, self._frame_counter = world.step, 0
        roi = self._roi
        exposure_s = self._exposure_ms * 1e-3
        readout_s = READOUT_S_PER_MPIX * roi.width * roi.height * 1e-6
        frames = np.empty((n_frames, roi.height, roi.width), dtype=np.uint16)
        stamps = np.empty(n_frames)
        truth_x = np.empty(n_frames)
        truth_y = np.empty(n_frames)
        for k in range(n_frames):
            t_start = world.clock.now()
            spot = world.spot_state(t_start + exposure_s / 2)
            shutter_open, intensity = world.collimator.optical_state(t_start + exposure_s / 2)
            light = intensity if shutter_open else 0.0
            frames[k] = self.expose(spot, light, self._frame_step, self._frame_counter)
            world.clock.sleep(exposure_s + readout_s)
            stamps[k] = t_start
            truth_x[k], truth_y[k] = spot.x_px, spot.y_px
            self._frame_counter += 1
        return FrameStack(
            frames=frames,
            timestamps_s=stamps,
            roi=roi,
            metadata={
                "exposure_ms": self._exposure_ms,
                "gain": self._gain,
                "backend": "sim",
                "step": self._frame_step,
                "truth_x_px": truth_x.tolist(),
                "truth_y_px": truth_y.tolist(),
            },
        )

    def expose(self, spot: SpotState, light: float, step: int, frame: int) -> np.ndarray:
        """One frame ``uint16 [rows, cols]`` of the current window with the star image at `spot`
        and the source at `light` (fraction of full output, 0 for a closed shutter), noise keyed
        by (seed, `step`, `frame`). `grab` takes each frame through here; so does
        ``station sim render``. Does not advance the simulator clock."""
        world = self.world
        roi = self._roi
        exposure_s = self._exposure_ms * 1e-3
        signal_e = self._signal(spot, roi, world.star_flux_e_per_s * exposure_s * light)
        background_e = world.background_e_per_s(_tuple(roi)) * exposure_s * light
        rng = frame_rng(world.seed, step, frame)
        return world.detector.expose(signal_e, exposure_s, _tuple(roi), rng, background_e)

    def _signal(self, spot: SpotState, roi: Roi, flux_e: float) -> np.ndarray:
        """Expected electrons in `roi`; the spot is rendered only in a box around its centre."""
        key = (spot, roi, flux_e)
        if self._last_render is not None and self._last_render[0] == key:
            return self._last_render[1]
        signal = np.zeros((roi.height, roi.width))
        if flux_e > 0:
            c0 = max(roi.col0, int(np.floor(spot.x_px)) - SPOT_HALF_SIZE_PX)
            r0 = max(roi.row0, int(np.floor(spot.y_px)) - SPOT_HALF_SIZE_PX)
            c1 = min(roi.col0 + roi.width, int(np.floor(spot.x_px)) + SPOT_HALF_SIZE_PX + 1)
            r1 = min(roi.row0 + roi.height, int(np.floor(spot.y_px)) + SPOT_HALF_SIZE_PX + 1)
            if c1 > c0 and r1 > r0:
                box = self.world.renderer.render(
                    spot.x_px,
                    spot.y_px,
                    (c0, r0, c1 - c0, r1 - r0),
                    flux_e,
                    field=spot.field,
                    defocus_mm=spot.defocus_mm,
                )
                signal[r0 - roi.row0 : r1 - roi.row0, c0 - roi.col0 : c1 - roi.col0] = box
        self._last_render = (key, signal)
        return signal


def _tuple(roi: Roi) -> tuple[int, int, int, int]:
    return (roi.col0, roi.row0, roi.width, roi.height)
