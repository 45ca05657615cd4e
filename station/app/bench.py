"""Bench assembly: the one place where real-or-simulated is decided.

`open_bench(config)` opens every device the config describes, real or simulated,
and yields a `Bench`. Procedures see only the device Protocols and the bench's
geometry helpers, so they cannot tell which they drive. On exit, whatever the
reason, every device is put in its safe state (stage halted, shutter closed) and
closed, and simulated emulators are stopped.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from station.analysis import geometry
from station.config import BenchConfig
from station.device_log import DeviceLog
from station.devices import STAGE_AXES, Camera, Collimator, Stage
from station.errors import DeviceError

if TYPE_CHECKING:
    from procedures.bench_protocol import Bench as BenchProtocol

log = logging.getLogger(__name__)


class Bench:
    """Open devices of one bench plus the nominal geometry that plans need.

    Implements `procedures.bench_protocol.Bench`, the Protocol plans and the engine are typed
    against (checked in tests/engine/test_bench_protocol.py and statically below the class).

    `stage`, `collimator`, `camera` follow `station.devices`. `world` is the
    simulated world for a simulated bench, else None (used only to score results
    against truth and to key the simulator's randomness by step).
    """

    def __init__(
        self,
        config: BenchConfig,
        stage: Stage,
        collimator: Collimator,
        camera: Camera,
        world=None,
        logs: dict[str, DeviceLog] | None = None,
    ) -> None:
        self.config = config
        self.stage = stage
        self.collimator = collimator
        self.camera = camera
        self.world = world
        self.mount = config.bench.mount
        self.logs = logs or {}
        self.move_timeout_s = config.stage.move_timeout_s
        self.ready_timeout_s = config.collimator.warmup_timeout_s
        self.settle_s = config.bench.settle_s
        self._t0 = time.monotonic()
        self._estimated_pose: dict[str, float] = {}

    # ------------------------------------------------------------ engine hooks

    @property
    def simulated(self) -> bool:
        return self.world is not None

    def begin_step(self, index: int) -> None:
        """Tell the bench a new procedure step starts (keys the simulator's randomness)."""
        if self.world is not None:
            self.world.set_step(index)

    def now(self) -> float:
        """Bench clock in seconds: simulated seconds on a simulated bench, else wall clock."""
        if self.world is not None:
            return self.world.clock.now()
        return time.monotonic() - self._t0

    def sleep(self, seconds: float) -> None:
        """Wait `seconds` on the bench clock (simulated seconds on a simulated bench)."""
        if self.world is not None:
            self.world.clock.sleep(seconds)
        elif seconds > 0:
            time.sleep(seconds)

    def attach_logs(self, directory: Path) -> None:
        """Write the bytes exchanged with each device to `directory/<device>.log`."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for name, device_log in self.logs.items():
            device_log.attach(directory / f"{name}.log")

    def safe_state(self) -> None:
        """Halt the stage and close the shutter. Never raises: a dead link is logged."""
        for device in (self.stage, self.collimator):
            try:
                device.safe_state()
            except Exception as error:  # noqa: BLE001 - safe state must reach every device
                log.error("safe state of %s failed: %s", getattr(device, "name", device), error)

    def check_pose(self, pose: Mapping[str, float]) -> list[str]:
        """Problems of `pose` against the configured workspace limits (empty if fine)."""
        problems = []
        for axis, value in pose.items():
            if axis not in STAGE_AXES:
                problems.append(f"unknown stage axis {axis!r}")
                continue
            lo, hi = self.config.stage.limits.get(axis, (-math.inf, math.inf))
            if not lo <= value <= hi:
                unit = "mm" if axis in "XYZ" else "deg"
                problems.append(f"{axis} = {value:.6g} {unit} is outside the limits [{lo}, {hi}]")
        return problems

    def estimate_step_s(self, step) -> float:
        """Modelled duration of an acquisition step in seconds (move + settle + frames).

        Steps are estimated in plan order: each move starts where the previous estimated step
        left the stage (the first from the stage's zero pose).
        """
        sim = self.config.sim
        v_mm_s = sim.stage.velocity_mm_s if sim else (self.config.stage.velocity or 5.0)
        v_deg_s = sim.stage.velocity_deg_s if sim else (self.config.stage.velocity or 2.0)
        move_s = 0.0
        pose = getattr(step, "pose", None)
        if pose:
            for axis, value in pose.items():
                delta = abs(value - self._estimated_pose.get(axis, 0.0))
                move_s = max(move_s, delta / (v_mm_s if axis in "XYZ" else v_deg_s))
            move_s += self.config.bench.settle_s + getattr(step, "settle_s", 0.0)
            self._estimated_pose.update(pose)
        frames = getattr(step, "frames", 0)
        exposure_s = self.config.camera.exposure_ms * 1e-3
        return move_s + frames * (exposure_s + 0.005)

    def describe(self) -> dict:
        """Identity of every device, and whether the bench is simulated."""
        info = {"simulated": self.simulated, "mount": self.mount}
        for name, device in (
            ("stage", self.stage),
            ("collimator", self.collimator),
            ("camera", self.camera),
        ):
            try:
                info[name] = device.identify()
            except DeviceError as error:
                info[name] = f"unavailable: {error}"
        return info

    def truth(self) -> dict | None:
        """The simulator's truth (simulated bench only), for scoring results."""
        return self.world.truth() if self.world is not None else None

    # ------------------------------------------------------------ nominal geometry

    def spot_offset_pose(
        self, dx_px: float, dy_px: float, base_pose: Mapping[str, float] | None = None
    ) -> dict[str, float]:
        """Detector mount: the stage pose that moves the spot by (dx, dy) px on the detector.

        Uses the nominal stage-to-detector mapping of `config.stage.axes` (unset rotation
        or scale count as 0 deg and 1).
        """
        axes = self.config.stage.axes
        pitch_mm = self.config.sensor.pixel_pitch_um * 1e-3
        angle = math.radians(axes.rotation_deg or 0.0)
        scale = axes.scale or 1.0
        rotation = np.array(
            [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
        )
        stage_px = np.linalg.solve(scale * rotation, np.array([dx_px, dy_px]))
        pose = dict(base_pose or {})
        pose[axes.spot_x_axis] = (
            pose.get(axes.spot_x_axis, 0.0) + axes.spot_x_sign * float(stage_px[0]) * pitch_mm
        )
        pose[axes.spot_y_axis] = (
            pose.get(axes.spot_y_axis, 0.0) + axes.spot_y_sign * float(stage_px[1]) * pitch_mm
        )
        return pose

    def nominal_principal_point_px(self) -> tuple[float, float]:
        s = self.config.sensor
        return ((s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0)

    def _nominal_camera(self) -> tuple[np.ndarray, float, float]:
        s = self.config.sensor
        return np.array(self.nominal_principal_point_px()), s.pixel_pitch_um, s.focal_length_mm

    def pose_for_pixel(self, x_px: float, y_px: float, roll_deg: float = 0.0) -> dict[str, float]:
        """Sensor mount: stage angles (U, V, W) that put the star at pixel (x, y), nominally.

        Nominal model: pinhole with the nominal focal length, principal point at the array
        centre, no distortion, no misalignment. `roll_deg` rolls the platform about its own Z
        axis (the boresight) after the tilt (docs/architecture.md).
        """
        centre, pitch_um, focal_mm = self._nominal_camera()
        ideal_mm = geometry.pixels_to_mm(np.array([[x_px, y_px]]), centre, pitch_um)
        direction = geometry.ideal_mm_to_direction(ideal_mm, focal_mm)[0]
        # The roll about the platform Z turns the sensor-frame direction about Z first.
        direction = geometry.rot_z(roll_deg) @ direction
        u_deg, v_deg, _ = geometry.pose_for_direction(direction[None])[0]
        u, v, w = geometry.body_roll_pose(float(u_deg), float(v_deg), roll_deg)
        return {"U": u, "V": v, "W": w}

    def predicted_pixel(self, pose: Mapping[str, float]) -> tuple[float, float]:
        """Sensor mount: nominal pixel of the star for a stage pose (inverse of pose_for_pixel)."""
        centre, pitch_um, focal_mm = self._nominal_camera()
        direction = geometry.star_directions_sensor([dict(pose)])
        pixel = geometry.mm_to_pixels(
            geometry.direction_to_ideal_mm(direction, focal_mm), centre, pitch_um
        )[0]
        return float(pixel[0]), float(pixel[1])


if TYPE_CHECKING:  # a static check: the assembly satisfies the Protocol plans are typed against
    _IMPLEMENTS: type[BenchProtocol] = Bench


# ---------------------------------------------------------------- assembly


@contextlib.contextmanager
def open_bench(config: BenchConfig, connect: bool = True, prepare: bool = True) -> Iterator[Bench]:
    """Open the bench described by `config`; safe state and close on exit, whatever happens.

    `connect=False` builds the devices without talking to them (dry runs: nothing moves);
    `prepare=False` connects but neither references the stage nor changes settings
    (`station check`).
    """
    world = None
    logs = {name: DeviceLog(name) for name in ("stage", "collimator")}
    opened: list = []
    try:
        if config.is_simulated or config.renders_through_pylon:
            from sim_backend.world import SimWorld

            world = SimWorld(config)
            stage_path, modbus_port = world.start()
            stage = _make_stage(config, stage_path, logs["stage"])
            collimator = _make_collimator(config, logs["collimator"], tcp_port=modbus_port)
            camera = _make_sim_camera(config, world)
        else:
            stage = _make_stage(config, config.stage.port, logs["stage"])
            collimator = _make_collimator(config, logs["collimator"])
            camera = _make_camera(config)
        bench = Bench(config, stage, collimator, camera, world=world, logs=logs)
        if connect:
            for device in (stage, collimator, camera):
                device.connect()
                opened.append(device)
            if prepare:
                _prepare(bench)
        yield bench
    finally:
        for device in opened[:2]:
            try:
                device.safe_state()
            except Exception as error:  # noqa: BLE001 - reach every device
                log.error("safe state of %s failed: %s", device.name, error)
        for device in reversed(opened):
            try:
                device.close()
            except Exception as error:  # noqa: BLE001
                log.error("closing %s failed: %s", device.name, error)
        if world is not None:
            world.stop()
        for device_log in logs.values():
            device_log.close()


def _prepare(bench: Bench) -> None:
    """Bring a freshly connected bench to a usable state: servo on, referenced, exposure set."""
    config = bench.config
    bench.stage.set_servo(True)
    if config.stage.reference_on_connect and not bench.stage.is_referenced():
        bench.stage.reference(timeout_s=config.stage.move_timeout_s)
    if config.stage.velocity is not None:
        bench.stage.set_velocity(config.stage.velocity)
    bench.camera.set_exposure_ms(config.camera.exposure_ms)
    bench.camera.set_gain(config.camera.gain)
    bench.collimator.set_intensity(config.collimator.intensity)


def _make_stage(config: BenchConfig, url: str, device_log: DeviceLog) -> Stage:
    from drivers.gcs_stage import GcsStage

    return GcsStage(
        url,
        baudrate=config.stage.baudrate,
        timeout_s=config.stage.timeout_s,
        transcript=device_log,
    )


def _make_collimator(
    config: BenchConfig, device_log: DeviceLog, tcp_port: int | None = None
) -> Collimator:
    from drivers.collimator_registers import RegisterMap
    from drivers.modbus_collimator import ModbusCollimator

    section = config.collimator
    register_map = RegisterMap.from_dict(section.registers) if section.registers else None
    if tcp_port is not None or section.transport == "tcp":
        return ModbusCollimator.tcp(
            host="127.0.0.1" if tcp_port is not None else section.host,
            port=tcp_port if tcp_port is not None else section.port,
            unit_id=section.unit_id,
            timeout_s=section.timeout_s,
            register_map=register_map,
            transcript=device_log,
        )
    return ModbusCollimator.rtu(
        port=section.serial_port,
        baudrate=section.baudrate,
        unit_id=section.unit_id,
        timeout_s=section.timeout_s,
        register_map=register_map,
        transcript=device_log,
    )


def _make_sim_camera(config: BenchConfig, world) -> Camera:
    """The simulated camera, or its frames served by pylon's emulator (`renders_through_pylon`)."""
    from sim_backend.camera import SimCamera

    sim_camera = SimCamera(world, config.camera.exposure_ms, config.camera.gain)
    if not config.renders_through_pylon:
        return sim_camera
    from station.app.sim_pylon import EMULATOR_SERIAL, EmulatedPylonCamera

    section = config.camera
    serial = section.serial or (None if section.user_name else EMULATOR_SERIAL)
    pylon_camera = _make_pylon_camera(config, pixel_format="Mono16", serial=serial)
    return EmulatedPylonCamera(sim_camera, pylon_camera)


def _make_pylon_camera(config: BenchConfig, pixel_format: str | None, serial: str | None):
    from drivers.camera_pylon import PylonCamera

    section = config.camera
    return PylonCamera(
        serial=serial,
        user_name=section.user_name,
        bit_depth=config.sensor.bit_depth,
        pixel_format=pixel_format,
        grab_timeout_s=section.grab_timeout_s,
    )


def _make_camera(config: BenchConfig) -> Camera:
    section = config.camera
    if section.backend == "opencv":
        from drivers.camera_opencv import OpenCvCamera

        return OpenCvCamera(index=section.index)
    if section.backend == "pylon":
        return _make_pylon_camera(config, section.pixel_format, section.serial)
    from drivers.camera_files import FrameFileCamera

    return FrameFileCamera(section.directory)
