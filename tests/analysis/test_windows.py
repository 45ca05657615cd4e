"""Star windows: location, cut-outs centred on the brightest pixel, typed errors."""

import numpy as np
import pytest

from station.analysis.windows import (
    cut_position_windows,
    cut_windows,
    dark_over,
    locate_star,
    quick_centroid,
)
from station.devices import Roi
from station.errors import AnalysisError, SaturatedFrame, StarNotFound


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


def test_position_windows_do_not_flip_at_a_half_pixel_position():
    """Noisy frames of a spot half-way between two pixels: one window for all of them (a
    per-frame brightest pixel flips), dark subtracted, raw peak kept for the saturation check."""
    rng = np.random.default_rng(3)
    clean = _spot(10.5, 8.0, bg=0.0)
    dark = np.full(clean.shape, 100.0) + rng.normal(0, 1.0, clean.shape)
    frames = clean + dark + rng.normal(0, 3.0, (40, *clean.shape))
    per_frame = cut_windows(frames, 0, 0, 5)[1]
    assert len(set(per_frame.tolist())) == 2  # the per-frame rule flips
    windows, col0, row0, raw_max = cut_position_windows(frames, 50, 60, 5, dark)
    assert len(set(col0.tolist())) == 1 and set(row0.tolist()) == {66}
    c = col0[0] - 50
    np.testing.assert_allclose(windows, frames[:, 6:11, c : c + 5] - dark[6:11, c : c + 5])
    np.testing.assert_allclose(raw_max, frames[:, 6:11, c : c + 5].max(axis=(1, 2)))


def test_dark_over_cuts_the_readout_window_and_refuses_a_smaller_dark():
    dark = np.arange(20 * 30, dtype=float).reshape(20, 30)
    part = dark_over(dark, 100, 200, Roi(105, 203, 10, 8))
    # bit-exact: a crop: exact
    np.testing.assert_array_equal(part, dark[3:11, 5:15])
    with pytest.raises(AnalysisError, match="does not cover"):
        dark_over(dark, 100, 200, Roi(95, 203, 10, 8))
