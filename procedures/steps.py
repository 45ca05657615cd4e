"""Step types a plan yields, and the record the engine sends back.

One step type, `Acquire`, is one unit of storage: the engine moves (if `pose`), waits on target,
settles, sets intensity and shutter, waits for the collimator to be ready (shutter open only),
sets the camera window and exposure, grabs `frames` frames, reads back pose and collimator
status, stores the step file and checkpoints. A dark is ``Acquire(..., shutter_open=False)``.

`StepRecord` (defined in `station.runfile`, the storage layer, and re-exported here) is what
the engine sends back into the plan after each step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from station.devices import STAGE_AXES, Roi
from station.files import json_normalise
from station.runfile import StepRecord


@dataclass(frozen=True)
class Acquire:
    """Move, expose and grab `frames` frames; stored as one step.

    `pose` holds any subset of the stage axes (X, Y, Z mm; U, V, W deg), None: do not move.
    `intensity` is a fraction of full output in [0, 1] (None: leave as is); `roi` the camera
    window (None: full sensor); `exposure_ms` None leaves the camera's exposure; `settle_s` is
    waited on the bench clock after the move; `meta` is JSON data stored with the step.
    """

    label: str
    pose: Mapping[str, float] | None
    frames: int
    shutter_open: bool = True
    intensity: float | None = None
    roi: Roi | None = None
    settle_s: float = 0.0
    exposure_ms: float | None = None
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.label, str) or not self.label:
            raise ValueError("Acquire.label must be a non-empty string")
        if isinstance(self.frames, bool) or not isinstance(self.frames, int) or self.frames < 1:
            raise ValueError(f"Acquire {self.label!r}: frames must be an int >= 1")
        if self.pose is not None:
            unknown = sorted(set(self.pose) - set(STAGE_AXES))
            if unknown:
                raise ValueError(
                    f"Acquire {self.label!r}: unknown stage axes {unknown}; use {STAGE_AXES}"
                )
            pose = {axis: float(self.pose[axis]) for axis in STAGE_AXES if axis in self.pose}
            if not all(math.isfinite(v) for v in pose.values()):
                raise ValueError(f"Acquire {self.label!r}: pose has non-finite values {pose}")
            object.__setattr__(self, "pose", pose)
        if self.intensity is not None and not 0.0 <= float(self.intensity) <= 1.0:
            raise ValueError(f"Acquire {self.label!r}: intensity must be in [0, 1]")
        if not self.settle_s >= 0.0:
            raise ValueError(f"Acquire {self.label!r}: settle_s must be >= 0")
        if self.exposure_ms is not None and not self.exposure_ms > 0.0:
            raise ValueError(f"Acquire {self.label!r}: exposure_ms must be > 0")
        try:
            meta = json_normalise(dict(self.meta))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Acquire {self.label!r}: meta must be JSON data ({exc})") from None
        object.__setattr__(self, "meta", meta)

    def to_json(self) -> dict[str, Any]:
        """The step as stored in its step file (``request``), compared on resume."""
        roi = self.roi
        return json_normalise(
            {
                "type": "acquire",
                "label": self.label,
                "pose": self.pose,
                "frames": self.frames,
                "shutter_open": self.shutter_open,
                "intensity": self.intensity,
                "roi": None if roi is None else [roi.col0, roi.row0, roi.width, roi.height],
                "settle_s": self.settle_s,
                "exposure_ms": self.exposure_ms,
                "meta": self.meta,
            }
        )


Step = Acquire
"""Every step type a plan may yield (a union if more types are ever needed)."""

__all__ = ["Acquire", "Step", "StepRecord"]
