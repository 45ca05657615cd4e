"""The model of a star window in the shift fit (Cao et al. eq. 11): the unit-flux ePSF of one
sampled table (`epsf_resample.SampledEpsf`) and its derivatives by the star position, for a batch
of windows (a single window is a batch of one: `WindowModel.design` is the one implementation of
the model that every fit calls). The values are those of `epsf_resample.render` (separable
windowed sinc, eq. 9), computed from a few per-star sines and cosines: with ``x = a - j`` (``a``
per star, ``j`` integer), ``sin(pi x) = (-1)^j sin(pi a)``.
"""

from __future__ import annotations

import math

import numpy as np

from station.analysis.epsf_resample import SampledEpsf
from station.errors import AnalysisError


def _lanczos_basis(taps: np.ndarray, half_width: float, m: int) -> np.ndarray:
    """``basis [6, 4 T]`` such that ``(S Sw, S Cw, C Sw, C Cw, f, 1) @ basis = (Ns Nw, -m (Nc Nw
    + Ns Ncw), 2 m Ns Nw, x)`` per tap ``q``, with ``x = f - q``, ``S, C = sin, cos(pi f)``,
    ``Sw, Cw = sin, cos(pi f / a)``: then the Lanczos kernel is ``Ns Nw / x^2`` and its derivative
    by the star ``(-m (Nc Nw + Ns Ncw) + 2 m Ns Nw / x) / x^2``. Here ``sinc = Ns / x``, ``win =
    Nw / x``, ``cos(pi x) = Nc``, ``cos(pi x / a) = Ncw``; ``sin(pi (f - q)) = (-1)^q S`` and the
    window's terms follow by angle addition, so the numerators are bilinear in (S, C) x (Sw, Cw)."""
    t = len(taps)
    hw = float(half_width)
    sign_q = 1.0 - 2.0 * (np.abs(taps) % 2)
    cq, sq = np.cos(np.pi * taps / hw), np.sin(np.pi * taps / hw)
    e, s, c = sign_q * hw / np.pi**2, sign_q / np.pi, sign_q * hw / np.pi
    zero = np.zeros(t)
    return np.array(
        [
            [cq * e, -m * sq * s, 2 * m * cq * e, zero],
            [-sq * e, -m * cq * s, -2 * m * sq * e, zero],
            [zero, -m * cq * c, zero, zero],
            [zero, m * sq * c, zero, zero],
            [zero, zero, zero, zero + 1.0],
            [zero, zero, zero, -taps],
        ]
    ).reshape(6, 4 * t)


class WindowModel:
    """The unit-flux model ``(P, dP/dsx, dP/dsy, 1)`` of windows against one sampled ePSF, with
    everything that depends only on the table prepared once and kept: per window shape, the
    zero-padded table expanded so that the samples a window row needs are contiguous (Lanczos
    kernel: each pixel needs ``2 ceil(a)`` samples per axis; ``w * 2 ceil(a)`` times the padded
    table's memory, 15 MB for 5 x 5 windows on a 16x table), or the sliding kernel rows (plain
    sinc: every sample). One-window fits work in buffers kept per window shape
    (`one_window_buffers`): one model must not serve single windows in several threads at once.

    Parameters
    ----------
    epsf : SampledEpsf
        The table; its spacing must be ``1 / M`` px with ``M`` an integer.
    """

    def __init__(self, epsf: SampledEpsf) -> None:
        m = round(1.0 / epsf.spacing_px)
        if m < 1 or abs(m * epsf.spacing_px - 1.0) > 1e-9:
            raise AnalysisError(
                f"ePSF table spacing {epsf.spacing_px} px is not 1/M px with M an integer; "
                "build the reference from an M x M grid."
            )
        self.epsf = epsf
        self.m = m
        self._shapes: dict[tuple[int, ...], tuple] = {}

    def _prepared(self, h: int, w: int) -> tuple:
        """What `design` needs per window shape, built once and kept: `_prepared_sinc` or
        `_prepared_lanczos`."""
        key = (h, w)
        if key not in self._shapes:
            if self.epsf.half_width is None:
                self._shapes[key] = self._prepared_sinc(h, w)
            else:
                self._shapes[key] = self._prepared_lanczos(h, w)
        return self._shapes[key]

    def _prepared_sinc(self, h: int, w: int) -> tuple:
        """Plain sinc: the square zero-padded table, the sample indices ``j`` at which the
        kernel is evaluated, their signs ``(-1)^j``, and the flat indices that gather the
        kernel matrices' rows from it."""
        m, table = self.m, self.epsf.samples
        rows, cols = table.shape
        size = max(rows, cols)
        padded = np.zeros((size, size))
        padded[:rows, :cols] = table
        lead = (max(h, w) - 1) * m
        j = np.arange(-lead, size)
        # the kernel at samples j, flat over (axis, kind, sample), kind = (w, dw/dstar):
        # row (kind, r) of the y kernel matrix is the y kernel at k - r m (k = 0 .. size - 1)
        n_j, k = len(j), np.arange(size)
        rows_y = [(2 + kind) * n_j + lead + k - r * m for kind in (0, 1) for r in range(h)]
        rows_x = [kind * n_j + lead + k - c * m for kind in (0, 1) for c in range(w)]
        return padded, j.astype(float), 1.0 - 2.0 * (j % 2), np.array(rows_y), np.array(rows_x)

    def _prepared_lanczos(self, h: int, w: int) -> tuple:
        """Lanczos: the zero-padded table expanded so that the samples a window row needs are
        contiguous, the gather offsets of a window's rows, the bounds of its first tap, the
        map from (column, row) of that tap to a gather index, and the kernel basis."""
        m, table = self.m, self.epsf.samples
        rows, cols = table.shape
        r = math.ceil(self.epsf.half_width)
        taps = np.arange(1 - r, r + 1)
        pad = (max(h, w) - 1) * m + 2 * r
        padded = np.zeros((rows + 2 * pad, cols + 2 * pad))
        padded[pad : pad + rows, pad : pad + cols] = table
        # view[row, col, c, i] = padded[row, col + c m + i]: a window's samples are rows
        # base_y + pad + (1 - r) + offsets, columns from base_x + pad + (1 - r); bases are
        # kept inside [lo, hi] so that every tap stays inside the padding
        s0, s1 = padded.strides
        view = np.lib.stride_tricks.as_strided(
            padded,
            shape=(padded.shape[0], padded.shape[1] - (w - 1) * m - 2 * r + 1, w, 2 * r),
            strides=(s0, s1, m * s1, s1),
            writeable=False,
        )
        # expanded[row * n_col + col] = view[row, col] flattened: one contiguous gather
        n_col = view.shape[1]
        expanded = np.ascontiguousarray(view).reshape(-1, w * 2 * r)
        offsets = (np.arange(h)[:, None] * m + np.arange(2 * r)[None, :]).ravel() * n_col
        lo = r - 1 - pad
        hi = np.array([cols, rows]) + pad - 1 - r - np.array([w - 1, h - 1]) * m
        gather = offsets + (pad + 1 - r) * (n_col + 1)  # + base_y n_col + base_x
        basis = _lanczos_basis(taps.astype(float), self.epsf.half_width, m)
        return expanded, gather, taps.astype(float), lo, hi, np.array([1.0, n_col]), basis

    def design(self, a: np.ndarray, h: int, w: int, out: np.ndarray | None = None) -> np.ndarray:
        """The unit-flux model of windows and its derivatives by the star position: the one
        implementation that the batch fit and the one-window fit both call.

        Parameters
        ----------
        a : array [n, 2]
            ``(pixel [0, 0] - star - origin) * M`` per window, (x, y), in table samples (the
            window's first pixel centre from the star, less the table's origin, over the sample
            spacing ``1 / M`` px).
        h, w : int
            Window rows and columns (px).
        out : array [n, h, w, 2, 2] or None
            Where to write the result (any strides, e.g. a view into a larger buffer); None:
            a new array.

        Returns
        -------
        array [n, h*w, 4], or `out`
            ``G = (P, dP/dsx, dP/dsy, 1)`` per pixel, row-major over the window: the model
            (table units per unit flux), its derivatives by the star's reference position
            (per px) and the background's column of ones. Given `out`, its ``[..., 0, 0]``,
            ``[..., 0, 1]``, ``[..., 1, 0]``, ``[..., 1, 1]`` hold those four and `out` is
            returned.
        """
        prep = self._prepared(h, w)
        if self.epsf.half_width is None:
            pairs = self._sinc_pairs(np.asarray(a, float), prep, h, w)
        else:
            pairs = self._lanczos_pairs(np.asarray(a, float), prep, h, w)
        if out is None:
            g = pairs.reshape(len(pairs), h * w, 4)  # a copy (``pairs`` is a transposed view)
            g[:, :, 3] = 1.0
            return g
        np.copyto(out, pairs)
        out[..., 1, 1] = 1.0
        return out

    def _sinc_pairs(self, a: np.ndarray, prep: tuple, h: int, w: int) -> np.ndarray:
        """`design` for the plain sinc kernel, as a view ``[n, h, w, 2, 2]``: per pixel
        ``[[P, dP/dsx], [dP/dsy, -]]`` (y kernel value or derivative, then x's). With
        ``x = a - j``, ``sin(pi x) = (-1)^j sin(pi a)``: one sine and cosine per window and axis
        give the kernel at every table sample, and the kernel matrices' rows for the window's
        pixels are gathered from it (pixels ``M`` samples apart)."""
        n = len(a)
        padded, j, sign_j, rows_y, rows_x = prep
        ai = np.round(a)
        fr = a - ai
        fr[np.abs(fr) < 1e-9] = 1e-9
        x = fr[:, :, None] - (j - ai[:, :, None])  # [n, 2, L]
        parity = (1.0 - 2.0 * (ai % 2))[:, :, None] * sign_j
        inv = 1.0 / x
        kap = np.empty((n, 2, 2, len(j)))  # axis, (w, dw/dstar), sample
        w_, dw_ = kap[:, :, 0], kap[:, :, 1]
        ang = np.pi * fr
        np.multiply(np.sin(ang)[:, :, None] * parity * inv, 1.0 / np.pi, out=w_)
        np.subtract(np.cos(ang)[:, :, None] * parity, w_, out=dw_)
        dw_ *= inv
        dw_ *= -self.m
        flat = kap.reshape(n, -1)
        ky = flat.take(rows_y, axis=1)  # [n, (kind, r), sample]
        kx = flat.take(rows_x, axis=1)
        out = np.matmul(ky @ padded, kx.transpose(0, 2, 1))  # [n, (a, r), (b, c)]
        return out.reshape(n, 2, h, 2, w).transpose(0, 2, 4, 1, 3)

    def _lanczos_pairs(self, a: np.ndarray, prep: tuple, h: int, w: int) -> np.ndarray:
        """`_sinc_pairs` for the Lanczos kernel: ``2 ceil(a)`` taps per axis at
        ``floor(a) + q``, their values and derivatives from `_lanczos_basis` and four products
        of per-window sines and cosines, the table samples gathered from the expanded table."""
        n, t = len(a), len(prep[2])
        expanded, gather, taps, lo, hi, to_start, basis = prep
        hw = self.epsf.half_width
        base = np.floor(a)  # taps at floor(a) + q: x = a - floor(a) - q
        frac = np.maximum(a - base, 1e-9)
        ang = np.empty((n, 2, 2))  # star, axis, (pi f, pi f / a)
        np.multiply(frac, np.pi, out=ang[..., 0])
        np.divide(ang[..., 0], hw, out=ang[..., 1])
        trig = np.empty((n, 2, 2, 2))  # star, axis, angle, (sin, cos)
        np.sin(ang, out=trig[..., 0])
        np.cos(ang, out=trig[..., 1])
        # (S Sw, S Cw, C Sw, C Cw, f, 1) per star and axis: (S, C) x (Sw, Cw), then f and 1
        coef = np.empty((n, 2, 3, 2))
        np.multiply(trig[:, :, 0, :, None], trig[:, :, 1, None, :], out=coef[:, :, :2])
        coef[:, :, 2, 0] = frac
        coef[:, :, 2, 1] = 1.0
        num = (coef.reshape(n, 2, 6) @ basis).reshape(n, 2, 4, t)  # star, axis, (nums, x), tap
        x = num[:, :, 3]
        inv = 1.0 / x
        ker = np.empty((n, 2, 2, t))  # axis, (w, dw/dstar), tap: numerators, then over x^2
        ker[:, :, 0] = num[:, :, 0]
        np.multiply(num[:, :, 2], inv, out=ker[:, :, 1])
        ker[:, :, 1] += num[:, :, 1]
        ker *= (inv * inv)[:, :, None]
        if hw != math.ceil(hw):
            ker *= (np.abs(x) < hw)[:, :, None]
        # the window's first table row and column (bases kept inside the padding) as one index
        start = np.minimum(np.maximum(base, lo), hi) @ to_start
        block = expanded.take(start.astype(np.intp)[:, None] + gather, axis=0)
        t1 = ker[:, 1][:, None] @ block.reshape(n, h, t, w * t)  # [n, r, a, (c, i)]
        t2 = t1.reshape(n, h * 2 * w, t) @ ker[:, 0].transpose(0, 2, 1)
        return t2.reshape(n, h, 2, w, 2).transpose(0, 1, 3, 2, 4)

    def one_window_buffers(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Buffers for fitting one ``h x w`` window at a time (kept per window shape, so one
        model must not serve single windows in several threads at once).

        Parameters
        ----------
        h, w : int
            Window rows and columns (px).

        Returns
        -------
        g : array [h*w, 5]
            The design ``(P, dP/dsx, dP/dsy, 1)`` with the window's pixel values (ADU) as a
            fifth column, so that ``g.T @ g`` holds the normal matrix and right-hand side.
        model_out : array [1, h, w, 2, 2]
            A view of ``g[:, :4]``, the `design` ``out`` that fills it.
        g_w : array [5, h*w]
            Room for ``g.T`` over the pixel variances.
        """
        key = (h, w, 1)
        if key not in self._shapes:
            g = np.empty((h, w, 5))
            model_out = g[None, :, :, :4].reshape(1, h, w, 2, 2)  # a view: splits the last axis
            self._shapes[key] = (g.reshape(h * w, 5), model_out, np.empty((5, h * w)))
        return self._shapes[key]
