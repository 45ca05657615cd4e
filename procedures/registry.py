"""The built-in procedures, listed once, and which ones each mount supports (in order).

Everything else about a procedure (roles, report section and arrays, acceptance limits) is
declared on its class (`procedures.base.Procedure`) and read from there.
"""

from __future__ import annotations

from collections.abc import Iterable

from procedures.base import Procedure
from procedures.distortion import Distortion
from procedures.reference_psf import ReferencePsf
from procedures.scurve import Scurve
from procedures.sky import Sky

# Sky takes its data from sky frames (`station sky`), not from a bench plan.
BUILT_IN: tuple[type[Procedure], ...] = (ReferencePsf, Scurve, Distortion, Sky)
PROCEDURES: dict[str, type[Procedure]] = {cls.name: cls for cls in BUILT_IN}

FULL_RUN_ORDER: dict[str, tuple[str, ...]] = {
    "detector": (ReferencePsf.name, Scurve.name),
    "sensor": (ReferencePsf.name, Distortion.name),
}


def declared_limits(procedures: Iterable[type[Procedure]]) -> dict[str, tuple[str, ...]]:
    """``{[acceptance] key: names of the procedures declaring it}``, in declaration order."""
    keys: dict[str, tuple[str, ...]] = {}
    for cls in procedures:
        for key in cls.acceptance_limits:
            keys[key] = (*keys.get(key, ()), cls.name)
    return keys


def acceptance_keys(*extra: type[Procedure]) -> dict[str, tuple[str, ...]]:
    """The limit keys an ``[acceptance]`` may name: the built-ins' and `extra`'s."""
    return declared_limits(with_built_in(*extra))


def with_built_in(*extra: type[Procedure]) -> tuple[type[Procedure], ...]:
    """The built-in procedures, then `extra` (an operator's own) unless one is already listed."""
    return BUILT_IN + tuple(cls for cls in extra if cls not in BUILT_IN)
