"""Render time per star window of the simulator (`make bench`; prints, asserts nothing).

.venv/bin/python bench/sim_render_speed.py
"""

from __future__ import annotations

import time

import numpy as np

from sim_backend.optics import OpticsSpec
from sim_backend.spot import PixelSpec, SpotRenderer

CASES = {
    "cao2019 (F/1.2, 600 nm, 10 um, fill 0.81, defocus 0.6 + coma 0.05)": (
        OpticsSpec(1.2, (600.0,), (1.0,), {4: 0.6, 8: 0.05}),
        PixelSpec(10.0, 0.81),
    ),
    "he2011-like (F/1.4, 3-line band, 6.59 um, defocus 0.5)": (
        OpticsSpec(1.4, (500.0, 600.0, 700.0), (1.0, 1.0, 1.0), {4: 0.5}),
        PixelSpec(6.59, 1.0),
    ),
}


def main(n_renders: int = 2000) -> None:
    rng = np.random.default_rng(0)
    for name, (optics, pixel) in CASES.items():
        renderer = SpotRenderer(optics, pixel)
        t0 = time.perf_counter()
        renderer.render(100.0, 100.0, (97, 97, 7, 7), 1.0)
        build_ms = (time.perf_counter() - t0) * 1e3
        print(f"{name}\n  ePSF state build (once per optical state): {build_ms:.0f} ms")
        for size in (7, 11, 15):
            xy = 500.0 + rng.uniform(-0.5, 0.5, size=(n_renders, 2))
            t0 = time.perf_counter()
            for x, y in xy:
                renderer.render(x, y, (500 - size // 2, 500 - size // 2, size, size), 1e4)
            per_ms = (time.perf_counter() - t0) / n_renders * 1e3
            print(f"  {size:2d} x {size:2d} window: {per_ms:.3f} ms per render")


if __name__ == "__main__":
    main()
