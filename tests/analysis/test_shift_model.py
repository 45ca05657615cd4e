"""The shift fit's one window model (`WindowModel.design`): the values and derivatives of
`render` (an independent evaluation of eq. 9, kernel by kernel), for a batch and for a batch of
one written into the one-window fit's buffers."""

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


def _stars(n: int, seed: int, on_samples: bool = False):
    """Window corners (px) and star positions (px) with the star inside the window; with
    `on_samples`, on the table's samples (every 1 / 4 px)."""
    rng = np.random.default_rng(seed)
    col0, row0 = rng.integers(-3, 3, n).astype(float), rng.integers(-3, 3, n).astype(float)
    sx = col0 + 1.0 + rng.uniform(0.0, W - 2.0, n)
    sy = row0 + 1.0 + rng.uniform(0.0, H - 2.0, n)
    if on_samples:
        sx, sy = np.round(sx * 4) / 4, np.round(sy * 4) / 4
    return col0, row0, sx, sy


def _design_and_render(m, half_width, on_samples):
    epsf = _table(m, half_width)
    col0, row0, sx, sy = _stars(40, seed=m, on_samples=on_samples)
    a = np.stack([(col0 - sx - epsf.origin_x_px) * m, (row0 - sy - epsf.origin_y_px) * m], 1)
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


@pytest.mark.parametrize("m, half_width", [(4, None), (16, 4.0)])
def test_a_batch_of_one_into_the_one_window_buffers_is_the_batch(m, half_width):
    """What the one-window fit computes (a batch of one, written into its buffers next to the
    window's pixels) is the batch's model of that window."""
    epsf = _table(m, half_width)
    model = WindowModel(epsf)
    col0, row0, sx, sy = _stars(12, seed=3)
    a = np.stack([(col0 - sx - epsf.origin_x_px) * m, (row0 - sy - epsf.origin_y_px) * m], 1)
    batch = model.design(a, H, W)
    g, model_out, _ = model.one_window_buffers(H, W)
    g[:, 4] = 7.0  # the window's column: left alone by the model
    for k in range(len(a)):
        assert model.design(a[k : k + 1], H, W, out=model_out) is model_out
        scale = np.abs(batch[k]).max(axis=0)
        assert np.all(np.abs(g[:, :4] - batch[k]) <= 1e-14 * scale), k
        assert np.all(g[:, 4] == 7.0)


def test_spacing_not_one_over_an_integer_is_refused():
    epsf = SampledEpsf(np.ones((9, 9)), -4.0, -4.0, 0.3)
    with pytest.raises(AnalysisError, match="1/M px"):
        WindowModel(epsf)
