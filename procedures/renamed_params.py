"""The one mapping of renamed procedure parameters (docs/run-format.md, "Parameter names").

Runs written before parameter groups (issue 20) store the reference grid's parameters of the
S-curve and the distortion map under names of their own. Reading such a run (``station
analyze``, ``report``, ``export``, ``--resume``: everything that rebuilds a procedure from a
run header, `Procedure.from_param_values`) maps each old name to its new one here. Given on the
command line or in a config, an old name is refused with a `ConfigError` naming the new key.

List parameters (``algorithms``, ``roll_radii_px``) were comma strings in those runs; they are
parsed by the list parameter's own parser (`procedures.base.split_list_text`), as a comma list
on the command line is, so they need no entry.

This module is data only: ``{procedure name: {old name: new name}}``.
"""

from __future__ import annotations

_REFERENCE_GRID = {
    "reference": "reference.run",
    "steps_per_pixel": "reference.steps_per_pixel",
    "reference_frames": "reference.frames_per_position",
    "reference_window_px": "reference.window_px",
}

RENAMED_PARAMS: dict[str, dict[str, str]] = {
    "scurve": {**_REFERENCE_GRID, "registration": "reference.registration"},
    "distortion": {
        **_REFERENCE_GRID,
        "reference_field_points": "reference.field_points",
        "reference_field_radius": "reference.field_radius",
        "reference_field_mode": "reference.field_mode",
    },
}
