"""The bench as a procedure sees it: what the engine drives and what plans read.

`station.app.bench.Bench` (the assembly of real or simulated devices) implements it; tests use
fakes. A plan is typed against it (``def plan(self, bench: Bench)``) and sees the devices only
through the Protocols of `station.devices`. A plan reads the bench's nominal geometry
(`pose_for_pixel`, `spot_offset_pose`, `predicted_pixel`, `nominal_principal_point_px`), its
`mount` and its `config`; it never commands a device: the engine does.

Times are seconds on the bench clock. Poses are ``{"X", "Y", "Z": mm, "U", "V", "W": deg}``
mappings (any subset); pixels are ``(x, y)`` in sensor pixels (docs/architecture.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from station.config import BenchConfig
from station.devices import Camera, Collimator, Stage

from .steps import Step


@runtime_checkable
class Bench(Protocol):
    """One bench: its devices, its config and mount, the engine's hooks, the nominal geometry.

    `move_timeout_s` bounds `wait_on_target`, `ready_timeout_s` bounds the collimator's
    `wait_ready`, `settle_s` is waited after every move (on top of the step's own `settle_s`).
    `mount` is the config's ``bench.mount`` (``"detector"`` or ``"sensor"``).
    """

    config: BenchConfig
    mount: str
    stage: Stage
    collimator: Collimator
    camera: Camera
    move_timeout_s: float
    ready_timeout_s: float
    settle_s: float

    # ---------------------------------------------------------------- the engine's hooks

    def begin_step(self, index: int) -> None:
        """Called before step `index` (1-based) executes; keys simulator randomness."""

    def safe_state(self) -> None:
        """Halt the stage, close the shutter. Never raises."""

    def check_pose(self, pose: Mapping[str, float]) -> list[str]:
        """Problems of `pose` against the workspace limits; empty if fine."""

    def estimate_step_s(self, step: Step) -> float:
        """Modelled duration of `step` (s)."""

    def now(self) -> float:
        """Bench clock (s)."""

    def sleep(self, seconds: float) -> None:
        """Wait `seconds` on the bench clock (settling)."""

    def describe(self) -> dict[str, Any]:
        """Identity of the devices (sim or real, models, serials): JSON data."""

    def attach_logs(self, directory: Path) -> None:
        """Append the bytes of every device link to ``directory/<device>.log`` from now on."""

    # ---------------------------------------------------------------- nominal geometry (plans)

    def nominal_principal_point_px(self) -> tuple[float, float]:
        """The array centre ``((W - 1) / 2, (H - 1) / 2)`` px: the nominal principal point."""

    def pose_for_pixel(self, x_px: float, y_px: float, roll_deg: float = 0.0) -> dict[str, float]:
        """Sensor mount: stage angles ``{"U", "V", "W"}`` (deg) that put the star at pixel
        (x, y) nominally, the platform rolled by `roll_deg` about its own Z axis."""

    def spot_offset_pose(
        self, dx_px: float, dy_px: float, base_pose: Mapping[str, float] | None = None
    ) -> dict[str, float]:
        """Detector mount: the stage pose that moves the spot by (dx, dy) px from `base_pose`."""

    def predicted_pixel(self, pose: Mapping[str, float]) -> tuple[float, float]:
        """Sensor mount: the star's nominal pixel (x, y) for a stage pose."""
