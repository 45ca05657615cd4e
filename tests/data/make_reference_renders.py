"""Writes tests/data/reference_renders.npz, the stored references of
tests/sim/test_sim_effects.py::test_configs_render_their_stored_reference_frames: what the
simulator renders for a few shipped configs.

For each config (CONFIGS) it keeps, about the spot home (the star at zero stage pose), a
15 x 15 px window of 4 renders at sub-pixel offsets (OFFSETS_PX) and of the 4 frames digitised
from them with the keyed noise of (seed, step 3, frame k):
  `<config>/signal_e`  float64 [4, 15, 15]  expected electrons of a 1e5 e- star
  `<config>/frame_adu` uint16  [4, 15, 15]  ADU of a 10 ms exposure on 50 e- of background
  `<config>/roi`       int64   [4]          the window (col0, row0, width, height)
The test compares renders within 1e-9 of their peak and frames within 1 ADU: numpy picks its SIMD
kernels per CPU, so a float render agrees across machines to rounding, not bit for bit.

Provenance: the recipe is the one of the former frame-hash fixture (tests/sim/fixtures/
frame_hashes_main.json, the SHA-256 of these same arrays, made with the renderer of the main
branch before the simulator's optical effects were added, commit 4e2cf78). When these references
were written (numpy 2.4.6, an AVX2 CPU), four of its five hashes came out bit for bit, and the
renderer of 4e2cf78 run on the same machine gave all five configs' arrays bit for bit (the
fifth hash, sim-cao2019-lab, had been made on another CPU). So the references of PLAIN_CONFIGS
are the old renderer's output; EFFECTS_CONFIGS (every optical effect on) is a regression
reference of the renderer as it was when this file was written.

Regenerate only after a deliberate change of the forward model, and say why in the commit:
    PYTHONPATH=. python tests/data/make_reference_renders.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim_backend.rng import frame_rng
from sim_backend.world import SimWorld
from station.config import load_config

ROOT = Path(__file__).resolve().parents[2]
OUT = Path(__file__).with_name("reference_renders.npz")
PLAIN_CONFIGS = (  # the shipped benches without the optical-effect keys
    "sim-cao2019-lab.toml",
    "sim-cao2019.toml",
    "sim-fieldpsf.toml",
    "sim-he2011.toml",
    "sim-wide25.toml",
)
EFFECTS_CONFIGS = ("sim-foreign-everything.toml",)  # every optical effect on
CONFIGS = PLAIN_CONFIGS + EFFECTS_CONFIGS
OFFSETS_PX = ((0.0, 0.0), (0.13, -0.37), (0.5, 0.25), (-0.41, 0.07))
HALF_WINDOW_PX = 7
FLUX_E = 1e5
EXPOSURE_S = 0.01
BACKGROUND_E = 50.0
NOISE_STEP = 3


def world_of(name: str) -> SimWorld:
    """The simulated bench of the shipped config `name`."""
    return SimWorld(load_config(ROOT / "station" / "configs" / name))


def render_case(world: SimWorld) -> dict[str, np.ndarray]:
    """The renders, frames and window of one bench (the arrays this script stores)."""
    x0, y0 = world.spot_home_px
    cx, cy = int(round(x0)), int(round(y0))
    size = 2 * HALF_WINDOW_PX + 1
    roi = (cx - HALF_WINDOW_PX, cy - HALF_WINDOW_PX, size, size)
    signals, frames = [], []
    for k, (dx, dy) in enumerate(OFFSETS_PX):
        signal = world.renderer.render(x0 + dx, y0 + dy, roi, FLUX_E)
        rng = frame_rng(world.seed, NOISE_STEP, k)
        frames.append(world.detector.expose(signal, EXPOSURE_S, roi, rng, BACKGROUND_E))
        signals.append(signal)
    return {"signal_e": np.array(signals), "frame_adu": np.array(frames), "roi": np.array(roi)}


def main() -> None:
    arrays = {}
    for name in CONFIGS:
        for key, value in render_case(world_of(name)).items():
            arrays[f"{name}/{key}"] = value
    np.savez_compressed(OUT, **arrays)
    print(f"wrote {OUT.relative_to(ROOT)} ({OUT.stat().st_size} bytes, {len(CONFIGS)} configs)")


if __name__ == "__main__":
    main()
