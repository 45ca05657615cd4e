"""Named reduced parameter sets of the built-in procedures, in one place: `station demo` (its
reduced phase scan), `station demo --quick` and the test suite's `sim_run` fixture use them.

A preset is a mapping of procedure parameter names to values, as `station run -p NAME=VALUE`
sets them; `preset(procedure, name, **overrides)` returns a copy with `overrides` on top. The
values are the ones the suite's figures were measured with: changing one moves those figures.
`DEMO` and `QUICK` are the per-procedure overrides of the demo's full runs.
"""

from __future__ import annotations

from typing import Any

from station.errors import ConfigError

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "reference-psf": {
        # 4 x 4 sub-pixel grid, 2 frames a position and 2 darks
        "tiny": {"frames_per_position": 2, "dark_frames": 2},
        # the same grid, 3 frames, 5 px window: 18 steps
        "small": {"frames_per_position": 3, "dark_frames": 3, "window_px": 5},
    },
    "scurve": {
        # the full demo's phase scan: 2 x 2 pixels a phase, 5 frames a visit
        "demo": {"phase_pixels": 2, "frames_per_position": 5},
        # a tiny phase scan: 7 x 7 phase nodes (enough for the fit's 3 harmonics), 2 x 2 pixels a
        # phase, 2 frames a visit; its own reference grid 2 x 2 sub-pixel steps of 2 frames
        "phase-tiny": {
            "phase_pixels": 2,
            "step_px": 0.142857,
            "frames_per_position": 2,
            "reference.steps_per_pixel": 2,
            "reference.frames_per_position": 2,
            "dark_frames": 2,
        },
        # a plain 0.5 px grid, plain centre of gravity, 2 frames a position
        "grid-cog": {
            "step_px": 0.5,
            "scan": "grid",
            "algorithms": ["cog"],
            "frames_per_position": 2,
        },
        # a plain 0.25 px grid over 1 x 0.5 px, four algorithms, 3 frames a position
        "grid-four": {
            "scan": "grid",
            "frames_per_position": 3,
            "dark_frames": 3,
            "step_px": 0.25,
            "span_x_px": 1.0,
            "span_y_px": 0.5,
            "algorithms": ["cog", "cog_sine", "resampling", "epsf_model"],
        },
        # a small phase scan: 4 x 4 nodes 0.25 px apart, each on 2 x 2 pixels, the noise model
        # stated (read noise 2.5 ADU, gain 2.0 e-/ADU), the two ePSF-based algorithms
        "phase-noise-stated": {
            "scan": "phase",
            "step_px": 0.25,
            "phase_pixels": 2,
            "frames_per_position": 2,
            "reference.frames_per_position": 2,
            "dark_frames": 2,
            "read_noise_adu": 2.5,
            "gain_e_per_adu": 2.0,
            "algorithms": ["resampling", "epsf_model"],
        },
    },
    "distortion": {
        # 7 x 7 field points of 3 frames, 5 roll steps, a reference grid of 3 frames
        "grid7": {
            "grid_n": 7,
            "frames_per_point": 3,
            "reference.frames_per_position": 3,
            "roll_steps": 5,
        },
        # 5 x 5 field points of 2 frames, no rolls, the Brown model
        "grid5-brown": {
            "grid_n": 5,
            "model": "brown",
            "frames_per_point": 2,
            "roll_steps": 0,
            "reference.frames_per_position": 2,
            "dark_frames": 2,
        },
        # a study's trial: 7 x 7 field points of 4 frames, the Brown model, no rolls
        "study-grid7": {
            "grid_n": 7,
            "model": "brown",
            "frames_per_point": 4,
            "roll_steps": 0,
            "reference.frames_per_position": 4,
            "dark_frames": 4,
        },
        # the coverage benchmark's trial: 11 x 11 field points of 5 frames, no rolls (the
        # principal point then comes from the joint fit alone)
        "study-grid11": {
            "grid_n": 11,
            "frames_per_point": 5,
            "reference.frames_per_position": 5,
            "dark_frames": 5,
            "roll_steps": 0,
        },
        # the small sky bench's calibration: 9 x 9 points of 3 frames, Gaussian centroids
        "sky-small": {
            "grid_n": 9,
            "frames_per_point": 3,
            "reference.frames_per_position": 3,
            "dark_frames": 3,
            "roll_steps": 0,
            "algorithm": "gauss",
        },
    },
}

# the demo's full runs: per procedure, the preset its sub-run starts from
DEMO = {"scurve": "demo"}
QUICK = {"reference-psf": "tiny", "scurve": "phase-tiny", "distortion": "grid5-brown"}
DEMO_SKY_FRAMES = 20  # sky frames of the demo's sky check
QUICK_SKY_FRAMES = 4  # ... of `station demo --quick`


def preset(procedure: str, name: str, **overrides: Any) -> dict[str, Any]:
    """A copy of preset `name` of `procedure` with `overrides` on top."""
    try:
        values = PRESETS[procedure][name]
    except KeyError:
        known = {proc: sorted(names) for proc, names in PRESETS.items()}
        raise ConfigError(
            [f"preset: no preset {name!r} of {procedure!r}; presets: {known}"], "presets"
        ) from None
    return {**values, **overrides}


def full_run_overrides(choice: dict[str, str], order: tuple[str, ...]) -> dict[str, dict]:
    """The per-procedure overrides of a full run of `order`: each procedure's chosen preset."""
    return {proc: preset(proc, choice[proc]) for proc in order if proc in choice}


def cli_args(values: dict[str, Any], prefix: str = "") -> list[str]:
    """`values` as `station run` options: ["-p", "PREFIXNAME=VALUE", ...] (`prefix` such as
    "scurve." names one procedure of a full run); a list is given as its comma list."""

    def text(value: Any) -> str:
        return ",".join(map(str, value)) if isinstance(value, list) else str(value)

    return [arg for name, v in values.items() for arg in ("-p", f"{prefix}{name}={text(v)}")]
