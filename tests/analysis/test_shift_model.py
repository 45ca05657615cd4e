"""The shift fit's one window model (`WindowModel.fill`): the values and derivatives of `render`
(an independent evaluation of eq. 9, kernel by kernel), for a batch and for one window in Python
floats into the one-window fit's kept buffers."""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis.epsf_resample import SampledEpsf, render
from station.analysis.shift_model import WindowModel
from station.errors import AnalysisError

H, W = 5, 4  # window rows, columns (px): not square, so x and y cannot be swapped unnoticed


def _table(m: int, half_width: float | None) -> SampledEpsf:
    """An asymmetric Gaussian ePSF sampled every 1 / m px over +-4 px."""
    u = np.arange(-4 * m, 4 * m + 1) / m
    g = np.exp(-0.5 * ((u[None, :] - 0.1) ** 2 / 0.7**2 + u[:, None] ** 2 / 0.9**2))
    return SampledEpsf(g / g.sum() * m * m, -4.0, -4.0, 1.0 / m, half_width)


def _offsets(epsf: SampledEpsf, n: int, seed: int, on_samples: bool = False):
    """Window corners and star positions (px), the star inside its window (with `on_samples`,
    on the table's samples), and `WindowModel.design`'s offsets ``a [n, 2]``."""
    m = round(1 / epsf.spacing_px)
    rng = np.random.default_rng(seed)
    col0, row0 = rng.integers(-3, 3, n).astype(float), rng.integers(-3, 3, n).astype(float)
    sx = col0 + 1.0 + rng.uniform(0.0, W - 2.0, n)
    sy = row0 + 1.0 + rng.uniform(0.0, H - 2.0, n)
    if on_samples:
        sx, sy = np.round(sx * m) / m, np.round(sy * m) / m
    a = np.stack([(col0 - sx - epsf.origin_x_px) * m, (row0 - sy - epsf.origin_y_px) * m], 1)
    return col0, row0, sx, sy, a


def _design_and_render(m, half_width, on_samples):
    epsf = _table(m, half_width)
    col0, row0, sx, sy, a = _offsets(epsf, 40, seed=m, on_samples=on_samples)
    g = WindowModel(epsf).design(a, H, W)
    p, px, py = render(epsf, col0[:, None] + np.arange(W), row0[:, None] + np.arange(H), sx, sy)
    return g, [v.reshape(40, H * W) for v in (p, px, py)]


@pytest.mark.parametrize("m, half_width", [(4, None), (4, 3.0), (4, 2.5), (16, 4.0)])
def test_design_is_render_with_its_derivatives(m, half_width):
    """Values to 1e-9 of their scale; derivatives to 1e-9 (sinc), 1e-7 (Lanczos: its
    numerators by angle addition over x^2 lose digits at taps near x = 0; measured against a
    long-double kernel, up to 2e-8 on a 16x table, where `render` stays near 1e-12)."""
    g, want = _design_and_render(m, half_width, on_samples=False)
    assert g.shape == (40, H * W, 4)
    assert np.abs(want[0]).max() > 0.01  # the stars are in their windows
    for k, tol in enumerate((1e-9, *[1e-9 if half_width is None else 1e-7] * 2)):
        err = np.abs(g[:, :, k] - want[k]).max()  # k: P, dP/dsx, dP/dsy
        assert err <= tol * np.abs(want[k]).max(), (k, err)
    assert np.all(g[:, :, 3] == 1.0)


@pytest.mark.parametrize("m, half_width", [(4, None), (16, 4.0)])
def test_design_on_the_table_samples(m, half_width):
    """On a sample phase (x = 0, where the kernel is 0 / 0) both evaluate the kernel 1e-9
    samples away: the values agree to 1e-9, the derivatives (cos - sinc) / x lose digits to
    cancellation there (about 1e-6 of their scale against a long-double kernel, in both)."""
    g, want = _design_and_render(m, half_width, on_samples=True)
    assert np.abs(g[:, :, 0] - want[0]).max() <= 1e-9 * np.abs(want[0]).max()
    for k in (1, 2):
        assert np.abs(g[:, :, k] - want[k]).max() <= 1e-4 * np.abs(want[k]).max(), k


@pytest.mark.parametrize("m, half_width", [(4, None), (4, 2.5), (16, 4.0)])
@pytest.mark.parametrize("on_samples", [False, True])
def test_one_window_in_floats_is_the_batch(m, half_width, on_samples):
    """One window at a time (Python floats, the kept buffers, the window's pixels beside the
    model) gives the batch's model of that window, to rounding."""
    epsf = _table(m, half_width)
    model = WindowModel(epsf)
    *_, a = _offsets(epsf, 12, seed=3, on_samples=on_samples)
    batch = model.design(a, H, W)
    one = model.one_window(H, W)
    assert model.one_window(H, W) is one  # kept
    for k in range(len(a)):
        one.data[0] = np.arange(H * W) + 7.0
        g = model.fill(one, float(a[k, 0]), float(a[k, 1]))
        assert g is one.g and g.shape == (1, H * W, 5)
        scale = np.abs(batch[k]).max(axis=0)
        assert np.all(np.abs(g[0, :, :4] - batch[k]) <= 1e-12 * scale), k
        assert np.all(g[0, :, 4] == np.arange(H * W) + 7.0)


def test_the_model_buffers_are_views_the_fill_writes_through():
    """`WindowDesign.products` is a view of the buffer `g` is gathered from (a silent copy
    would leave `g` stale)."""
    for half_width in (None, 4.0):
        model = WindowModel(_table(4, half_width))
        out = model.window_design(3, H, W)
        assert np.shares_memory(out.products, out.flat_all)
        assert np.shares_memory(out.data, out.flat_all)


@pytest.mark.parametrize("half_width", [None, 4.0])
def test_the_head_of_a_design_is_a_design_of_its_first_windows(half_width):
    """`WindowDesign.head` (the batch fit's design once stars have converged): views of the
    first windows' share of the buffers, filling as a new design of that many windows does."""
    model = WindowModel(_table(4, half_width))
    *_, a = _offsets(model.epsf, 9, seed=5)
    full = model.window_design(9, H, W)
    head = full.head(4)
    assert head.n == 4 and np.shares_memory(head.flat_all, full.flat_all)
    head.data[:] = np.arange(4 * H * W).reshape(4, H * W)
    g = model.fill(head, a[5:, 0], a[5:, 1])
    fresh = model.window_design(4, H, W)
    fresh.data[:] = head.data
    want = model.fill(fresh, a[5:, 0], a[5:, 1])
    assert g.shape == (4, H * W, 5)
    assert np.array_equal(g, want)


def test_spacing_not_one_over_an_integer_is_refused():
    epsf = SampledEpsf(np.ones((9, 9)), -4.0, -4.0, 0.3)
    with pytest.raises(AnalysisError, match="1/M px"):
        WindowModel(epsf)
