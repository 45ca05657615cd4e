"""Star windows: location, cut-outs centred on the brightest pixel, typed errors."""

import numpy as np
import pytest

from station.analysis.windows import cut_windows, locate_star, quick_centroid
from station.errors import SaturatedFrame, StarNotFound


def _spot(x, y, shape=(21, 21), sigma=0.8, flux=5000.0, bg=100.0):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return bg + flux * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2)) / (
        2 * np.pi * sigma**2
    )


def test_locate_cut_and_quick_centroid():
    frame = _spot(12.3, 8.6)
    assert locate_star(frame) == (12, 9)
    windows, col0, row0 = cut_windows(frame[None], 100, 200, 5)
    assert (col0[0], row0[0]) == (110, 207)  # sensor offsets of window pixel [0, 0]
    x, y = quick_centroid(frame)
    assert x == pytest.approx(12.3, abs=0.05) and y == pytest.approx(8.6, abs=0.05)


def test_no_star_edge_and_saturation_are_typed_errors():
    rng = np.random.default_rng(1)
    with pytest.raises(StarNotFound, match="no star found"):
        locate_star(100 + rng.normal(0, 2, (21, 21)))
    with pytest.raises(StarNotFound, match="too close to the edge"):
        cut_windows(_spot(0.2, 10.0)[None], 0, 0, 5)
    with pytest.raises(SaturatedFrame, match="lower the collimator intensity"):
        cut_windows(_spot(10.0, 10.0)[None], 0, 0, 5, saturation_adu=500.0)
    assert quick_centroid(_spot(0.0, 10.0)) is None
