"""Many star spots at once: `SpotRenderer.render`'s folded-spectrum evaluation, batched.

A sky frame holds hundreds of stars. Each one's box is the contraction of the cached folded ePSF
spectrum with two phase vectors and an L x L inverse FFT (sim_backend/spot.py); here the stars of
one optical state go through that contraction together (one matrix product for the row phases,
one batched product for the column phases, one batched FFT), which gives the same numbers as
rendering them one by one (to rounding, ~1e-15 of the peak) several times faster.
"""

from __future__ import annotations

from math import ceil

import numpy as np

from sim_backend.spot import SpotRenderer


def render_boxes(
    renderer: SpotRenderer,
    x_px: np.ndarray,
    y_px: np.ndarray,
    state_key_field: tuple[float, float],
    chunk: int = 64,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit-flux ePSF boxes of stars at sensor positions (x_px, y_px) [n], all in the optical
    state of field (hx, hy): (boxes [n, L, L], box col0 [n], box row0 [n]), box pixel [r, c]
    being sensor pixel (col0 + c, row0 + r); the box of each star is ``SpotRenderer.render``'s
    (pixels with ``-L/2 <= c - x < L/2``), negatives clipped to 0 as there."""
    state = renderer._state(state_key_field, 0.0)
    lp = renderer.period_px
    x = np.asarray(x_px, dtype=np.float64)
    y = np.asarray(y_px, dtype=np.float64)
    bx0 = np.array([ceil(v - lp / 2) for v in x], dtype=np.int64)
    by0 = np.array([ceil(v - lp / 2) for v in y], dtype=np.int64)
    xb, yb = x - bx0, y - by0
    n = np.arange(-state.n_blocks, state.n_blocks)
    m = np.arange(lp)
    folded = state.folded.reshape(n.size, -1)  # [n_y, (m_y, n_x, m_x)]
    out = np.empty((x.size, lp, lp))
    for lo in range(0, x.size, chunk):
        sl = slice(lo, lo + chunk)
        fy = yb[sl] - np.floor(yb[sl])
        fx = xb[sl] - np.floor(xb[sl])
        phase_ny = np.exp(-2j * np.pi * np.outer(fy, n))  # [b, n_y]
        phase_nx = np.exp(-2j * np.pi * np.outer(fx, n))  # [b, n_x]
        partial = (phase_ny @ folded).reshape(-1, lp, n.size, lp)  # [b, m_y, n_x, m_x]
        g = np.einsum("bynx,bn->byx", partial, phase_nx)
        g *= np.exp(-2j * np.pi * np.outer(yb[sl], m) / lp)[:, :, None]
        g *= np.exp(-2j * np.pi * np.outer(xb[sl], m) / lp)[:, None, :]
        out[sl] = np.fft.ifft2(g).real
    np.maximum(out, 0.0, out=out)
    return out, bx0, by0
