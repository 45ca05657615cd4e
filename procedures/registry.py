"""The built-in procedures by name, and which ones each mount supports (in order)."""

from __future__ import annotations

from procedures.base import Procedure
from procedures.distortion import Distortion
from procedures.reference_psf import ReferencePsf
from procedures.scurve import Scurve

PROCEDURES: dict[str, type[Procedure]] = {
    ReferencePsf.name: ReferencePsf,
    Scurve.name: Scurve,
    Distortion.name: Distortion,
}

FULL_RUN_ORDER: dict[str, tuple[str, ...]] = {
    "detector": (ReferencePsf.name, Scurve.name),
    "sensor": (ReferencePsf.name, Distortion.name),
}
