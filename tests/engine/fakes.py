"""Fake bench for engine tests: deterministic devices implementing `station.devices`.

The camera draws a Gaussian spot where the stage pose puts it (X, Y mm -> 10 px/mm) plus noise
keyed by ``SeedSequence([seed, step, frame])``, so a frame is the same however a run got there.
The bench writes its device state (shutter, motion, safe-state calls) to `state_file` on every
change, so a test in another process can check the safe state after a signal.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from station.devices import STAGE_AXES, CollimatorStatus, FrameStack, Roi
from station.errors import DeviceError

SENSOR_W_PX = 40
SENSOR_H_PX = 30
PX_PER_MM = 10.0
LIMIT_MM = 1.0


class _State:
    """Device state shared by the fakes, mirrored to a JSON file."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.data: dict[str, Any] = {
            "shutter_open": False,
            "moving": False,
            "halts": 0,
            "safe_state_calls": 0,
            "moves": 0,
            "grabs": 0,
        }
        self.save()

    def set(self, **fields: Any) -> None:
        self.data.update(fields)
        self.save()

    def save(self) -> None:
        if self.path is None:
            return
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data))
        os.replace(tmp, self.path)


class _FakeDevice:
    """What the fakes share: a link with nothing to open or close, and an identity."""

    kind = ""

    def connect(self) -> None: ...
    def close(self) -> None: ...

    def identify(self) -> str:
        return f"fake {self.kind}"


class FakeStage(_FakeDevice):
    name = "stage"
    kind = "hexapod"

    def __init__(self, state: _State, move_sleep_s: float) -> None:
        self._state = state
        self.move_sleep_s = move_sleep_s
        self.pose = dict.fromkeys(STAGE_AXES, 0.0)
        self.step_index = 0  # set by the bench
        self.fail_at_step: dict[int, DeviceError] = {}  # wait_on_target of that step raises

    def reference(self, timeout_s: float = 60.0) -> None: ...

    def is_referenced(self) -> bool:
        return True

    def set_servo(self, on: bool) -> None: ...

    def move_absolute(self, target: Mapping[str, float]) -> None:
        self.pose.update({k: float(v) for k, v in target.items()})
        self._state.set(moving=True, moves=self._state.data["moves"] + 1)

    def move_relative(self, delta: Mapping[str, float]) -> None:
        self.move_absolute({k: self.pose[k] + v for k, v in delta.items()})

    def wait_on_target(self, timeout_s: float) -> None:
        if self.step_index in self.fail_at_step:
            raise self.fail_at_step[self.step_index]
        time.sleep(self.move_sleep_s)  # a kill or signal lands here, mid-move
        self._state.set(moving=False)

    def position(self) -> dict[str, float]:
        return dict(self.pose)

    def velocity(self) -> float:
        return 1.0

    def set_velocity(self, velocity: float) -> None: ...

    def soft_limits(self) -> dict[str, tuple[float, float]]:
        return {axis: (-LIMIT_MM, LIMIT_MM) for axis in STAGE_AXES}

    def halt(self) -> None:
        self._state.set(moving=False, halts=self._state.data["halts"] + 1)

    def safe_state(self) -> None:
        self.halt()


class FakeCollimator(_FakeDevice):
    name = kind = "collimator"

    def __init__(self, state: _State) -> None:
        self._state = state
        self._intensity = 0.5

    def set_intensity(self, fraction: float) -> None:
        self._intensity = float(fraction)

    def intensity(self) -> float:
        return self._intensity

    def open_shutter(self) -> None:
        self._state.set(shutter_open=True)

    def close_shutter(self) -> None:
        self._state.set(shutter_open=False)

    def status(self) -> CollimatorStatus:
        return CollimatorStatus(
            ready=True,
            warming_up=False,
            lamp_fault=False,
            over_temperature=False,
            shutter_open=self._state.data["shutter_open"],
            intensity=self._intensity,
            temperature_c=25.0,
            lamp_hours=12.5,
        )

    def wait_ready(self, timeout_s: float) -> None: ...

    def safe_state(self) -> None:
        self.close_shutter()


class FakeCamera(_FakeDevice):
    name = kind = "camera"
    width_px = SENSOR_W_PX
    height_px = SENSOR_H_PX
    bit_depth = 12

    def __init__(self, bench: FakeBench, seed: int) -> None:
        self._bench = bench
        self.seed = seed
        self._roi: Roi | None = None
        self._exposure_ms = 10.0
        self.fail_at_step: dict[int, DeviceError] = {}

    def set_exposure_ms(self, exposure_ms: float) -> None:
        self._exposure_ms = float(exposure_ms)

    def exposure_ms(self) -> float:
        return self._exposure_ms

    def set_gain(self, gain: float) -> None: ...

    def set_roi(self, roi: Roi | None) -> None:
        self._roi = roi

    def roi(self) -> Roi:
        return self._roi or Roi(0, 0, self.width_px, self.height_px)

    def grab(self, n_frames: int) -> FrameStack:
        step = self._bench.step_index
        if step in self.fail_at_step:
            raise self.fail_at_step[step]
        roi = self.roi()
        stage = self._bench.stage.pose
        x0 = (self.width_px - 1) / 2 + PX_PER_MM * stage["X"]
        y0 = (self.height_px - 1) / 2 + PX_PER_MM * stage["Y"]
        cols = roi.col0 + np.arange(roi.width)
        rows = roi.row0 + np.arange(roi.height)
        lit = self._bench.state.data["shutter_open"]
        spot = 2000.0 * np.exp(
            -((cols[None, :] - x0) ** 2 + (rows[:, None] - y0) ** 2) / (2 * 1.5**2)
        )
        frames = np.empty((n_frames, roi.height, roi.width), dtype=np.uint16)
        for k in range(n_frames):
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, step, k]))
            image = 100.0 + (spot if lit else 0.0) + rng.normal(0.0, 5.0, spot.shape)
            frames[k] = np.clip(np.round(image), 0, 4095).astype(np.uint16)
        self._bench.state.set(grabs=self._bench.state.data["grabs"] + 1)
        t0 = self._bench.now()
        return FrameStack(frames, t0 + 0.01 * np.arange(n_frames), roi, {"gain": 1.0})


class FakeBench:
    """Implements the engine's `Bench` protocol with the fakes above (wall clock)."""

    move_timeout_s = 5.0
    ready_timeout_s = 5.0
    settle_s = 0.0

    def __init__(
        self, *, seed: int = 7, move_sleep_s: float = 0.0, state_file: Path | None = None
    ) -> None:
        self.state = _State(state_file)
        self.stage = FakeStage(self.state, move_sleep_s)
        self.collimator = FakeCollimator(self.state)
        self.camera = FakeCamera(self, seed)
        self.step_index = 0
        self.steps_begun: list[int] = []
        self.log_dirs: list[Path] = []
        self._t0 = time.monotonic()

    def begin_step(self, index: int) -> None:
        self.step_index = self.stage.step_index = index
        self.steps_begun.append(index)

    def safe_state(self) -> None:
        self.stage.safe_state()
        self.collimator.safe_state()
        self.state.set(safe_state_calls=self.state.data["safe_state_calls"] + 1)

    def check_pose(self, pose: Mapping[str, float]) -> list[str]:
        return [
            f"{axis} = {value} is outside [-{LIMIT_MM}, {LIMIT_MM}]"
            for axis, value in pose.items()
            if abs(value) > LIMIT_MM
        ]

    def estimate_step_s(self, step: Any) -> float:
        return (0.5 if step.pose else 0.0) + 0.1 * step.frames

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)

    def describe(self) -> dict[str, Any]:
        return {"simulated": True, "kind": "fake", "seed": self.camera.seed}

    def attach_logs(self, devices_dir: Path) -> None:
        self.log_dirs.append(Path(devices_dir))
        with open(Path(devices_dir) / "fake.log", "a") as f:
            f.write("attached\n")
