"""The model of a star window in the shift fit (Cao et al. eq. 11): the unit-flux ePSF of one
sampled table (`epsf_resample.SampledEpsf`) and its derivatives by the star position, for a batch
of windows; one window is a batch of one (`WindowModel.fill` is the one implementation that the
batch fit and the one-window fit both call). The values are those of `epsf_resample.render`
(separable windowed sinc, eq. 9), computed from a few per-star sines and cosines: with
``x = a - j`` (``a`` per star, ``j`` integer), ``sin(pi x) = (-1)^j sin(pi a)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from station.analysis.epsf_resample import SampledEpsf
from station.errors import AnalysisError


class _Arithmetic(NamedTuple):
    """The few functions the per-star terms need, for Python floats (one window: a numpy call
    costs more than the arithmetic) or for arrays over a batch; the formulas are written once."""

    floor: object
    round: object  # to the nearest integer, halves to even
    maximum: object
    minimum: object
    copysign: object
    sin: object
    cos: object
    index: object  # a table row or column as an index


_FLOATS = _Arithmetic(math.floor, round, max, min, math.copysign, math.sin, math.cos, int)
_ARRAYS = _Arithmetic(
    np.floor,
    np.round,
    np.maximum,
    np.minimum,
    np.copysign,
    np.sin,
    np.cos,
    lambda v: v.astype(np.intp),
)


def _both_axes(basis: np.ndarray) -> np.ndarray:
    """One axis's coefficients-to-kernel map ``basis [k, 4 L]`` (four parts of ``L`` samples)
    for both axes at once: rows x coefficients, then y; columns (part, axis, sample), so that
    each part of the product is contiguous per star for the kernel's arithmetic."""
    k, n = basis.shape
    out = np.zeros((2, k, 4, 2, n // 4))
    out[0, :, :, 0] = basis.reshape(k, 4, n // 4)
    out[1, :, :, 1] = basis.reshape(k, 4, n // 4)
    return out.reshape(2 * k, 2 * n)


def _sinc_basis(j: np.ndarray, m: int) -> np.ndarray:
    """``basis [4, 4 L]`` such that ``(S, C, a, 1) @ basis = (sin(pi x) / pi, -m cos(pi x),
    m sin(pi x) / pi, x)`` at the samples ``j`` (``x = a - j``), with ``S, C = (-1)^round(a)
    sin, cos(pi f)`` and ``f = a - round(a)``: ``sin(pi x) = (-1)^j S``. Then the sinc kernel is
    ``(sin(pi x) / pi) / x`` and its derivative by the star
    ``(-m cos(pi x) + (m sin(pi x) / pi) / x) / x``."""
    sign_j = 1.0 - 2.0 * (j % 2)
    zero = np.zeros(len(j))
    return np.array(
        [
            [sign_j / np.pi, zero, m * sign_j / np.pi, zero],
            [zero, -m * sign_j, zero, zero],
            [zero, zero, zero, zero + 1.0],
            [zero, zero, zero, -j],
        ]
    ).reshape(4, 4 * len(j))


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


def _sinc_terms(a, ops: _Arithmetic) -> tuple:
    """Per star, one axis: the `_sinc_basis` coefficients ``(S, C, a, 1)`` of offsets ``a``
    (table samples; floats or arrays [n]), ``a`` moved to 1e-9 samples from its nearest sample
    when closer (where the kernel is 0 / 0). The fraction ``f = a - round(a)`` is taken from
    the moved ``a`` exactly, so that ``x = a - j`` at the nearest sample is ``f`` to the bit:
    the derivative ``(cos(pi x) - sinc(x)) / x`` cancels there."""
    base = ops.round(a)
    f = a - base
    a = base + ops.copysign(ops.maximum(abs(f), 1e-9), f)
    f = a - base  # exact: |f| <= 0.5
    parity = 1.0 - 2.0 * (base % 2)
    ang = math.pi * f
    return ops.sin(ang) * parity, ops.cos(ang) * parity, a, f * 0.0 + 1.0


def _lanczos_terms(a, half_width: float, ops: _Arithmetic) -> tuple:
    """Per star, one axis: the `_lanczos_basis` coefficients ``(S Sw, S Cw, C Sw, C Cw, f, 1)``
    of offsets ``a`` (table samples; floats or arrays [n]) and the first tap ``floor(a)``."""
    base = ops.floor(a)
    f = ops.maximum(a - base, 1e-9)
    s, c = ops.sin(math.pi * f), ops.cos(math.pi * f)
    sw, cw = ops.sin(math.pi / half_width * f), ops.cos(math.pi / half_width * f)
    return (s * sw, s * cw, c * sw, c * cw, f, f * 0.0 + 1.0), base


class WindowDesign:
    """The buffers one `WindowModel.fill` of ``n`` windows of ``h x w`` px works in (made by
    `WindowModel.window_design`), and what it gives: ``g [n, h*w, 5]``, per pixel (row-major)
    the unit-flux model ``P`` (table units), its derivatives by the star's x and y (per px), 1
    (the background's column) and the window's pixel value (ADU; put it in ``data [n, h*w]``
    before the fill), so that ``g^T W g`` holds the weighted normal matrix and its right-hand
    side. Every fill overwrites the buffers; ``g_over_var [n, 5, h*w]`` is room for ``g^T`` over
    the pixel variances. Every buffer has the window as its first axis (``buffers``), and the
    kernel's views of them are made by ``views(buffers)``, so that `head` can hand out the
    first windows' share."""

    def __init__(
        self, h: int, w: int, products_shape: tuple, prepared: tuple, buffers: dict, views
    ) -> None:
        flat = buffers["flat"]  # per window: the products (4 h w), 1, the window (h w)
        self.n, self.h, self.w = len(flat), h, w
        self.prepared = prepared  # the model's constants for this window shape
        self.buffers, self._views, self._products_shape = buffers, views, products_shape
        self.data = flat[:, 4 * h * w + 1 :]
        # the products as the kernel's last product writes them (copy=False refuses a copy)
        self.products = np.reshape(flat[:, : 4 * h * w], (self.n, *products_shape), copy=False)
        self.flat_all = flat.reshape(-1)
        # the flat indices in `flat_all` that lay every window's products out as `g`
        self.layout = buffers["layout"]
        self.g, self.g_over_var = buffers["g"], buffers["g_over_var"]
        self.scratch = views(buffers)  # the kernel's buffers and views of them

    def head(self, n: int) -> WindowDesign:
        """The design of this one's first windows.

        Parameters
        ----------
        n : int
            How many of the first windows (at most ``self.n``).

        Returns
        -------
        WindowDesign
            A design of ``n`` windows in views of this one's buffers (no new memory: a fill of
            either overwrites the other's).
        """
        buffers = {name: array[:n] for name, array in self.buffers.items()}
        return WindowDesign(
            self.h, self.w, self._products_shape, self.prepared, buffers, self._views
        )


def _design_buffers(n: int, h: int, w: int, layout: np.ndarray) -> dict:
    """`WindowDesign`'s own buffers for ``n`` windows: the products, 1 and the window per
    window (flat), ``g``, ``g_over_var`` and the flat indices that gather ``g`` from ``layout``
    (one window's, [h*w, 5])."""
    flat = np.empty((n, 5 * h * w + 1))
    flat[:, 4 * h * w] = 1.0
    return {
        "flat": flat,
        "g": np.empty((n, h * w, 5)),
        "g_over_var": np.empty((n, 5, h * w)),
        "layout": np.arange(n)[:, None, None] * flat.shape[1] + layout,
    }


class WindowModel:
    """The unit-flux model ``(P, dP/dsx, dP/dsy, 1)`` of windows against one sampled ePSF, with
    everything that depends only on the table prepared once per window shape and kept: the
    zero-padded table expanded so that the samples a window row needs are contiguous (Lanczos
    kernel: each pixel needs ``2 ceil(a)`` samples per axis; ``w * 2 ceil(a)`` times the padded
    table's memory, 15 MB for 5 x 5 windows on a 16x table), or the sliding kernel rows (plain
    sinc: every sample). The one-window `WindowDesign` is kept per window shape
    (`one_window`): one model must not serve single windows in several threads at once.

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
        self._shapes: dict[tuple[int, int], tuple] = {}
        self._one_window: dict[tuple[int, int], WindowDesign] = {}

    def design(self, a: np.ndarray, h: int, w: int) -> np.ndarray:
        """Unit-flux model and its derivatives of windows, as a new array.

        Parameters
        ----------
        a : array [n, 2]
            ``(pixel [0, 0] - star - origin) * M`` per window, (x, y), in table samples (the
            window's first pixel centre from the star, less the table's origin, over the sample
            spacing ``1 / M`` px).
        h, w : int
            Window rows and columns (px).

        Returns
        -------
        array [n, h*w, 4]
            ``G = (P, dP/dsx, dP/dsy, 1)`` per pixel, row-major over the window: the model
            (table units per unit flux), its derivatives by the star's reference position
            (per px) and the background's column of ones.
        """
        a = np.asarray(a, float)
        out = self.window_design(len(a), h, w)
        return self.fill(out, a[:, 0], a[:, 1])[:, :, :4].copy()

    def window_design(self, n: int, h: int, w: int) -> WindowDesign:
        """New buffers for a `fill` of windows.

        Parameters
        ----------
        n : int
            Number of windows.
        h, w : int
            Window rows and columns (px).

        Returns
        -------
        WindowDesign
            Buffers for `fill`, the model's constants for this window shape prepared (or kept
            from an earlier call); put the windows' pixels in its ``data`` before the fill.
        """
        prepared = self._prepared(h, w)
        buffers = _design_buffers(n, h, w, prepared[-1])
        if self.epsf.half_width is None:
            size = prepared[0].shape[0]
            n_j = size + (max(h, w) - 1) * self.m
            buffers.update(_sinc_buffers(n, h, w, n_j, size, prepared[2:4]))
            return WindowDesign(h, w, (2 * h, 2 * w), prepared, buffers, _sinc_views)
        t = 2 * math.ceil(self.epsf.half_width)
        buffers.update(_lanczos_buffers(n, h, w, t))
        return WindowDesign(h, w, (2 * h * w, 2), prepared, buffers, _lanczos_views)

    def one_window(self, h: int, w: int) -> WindowDesign:
        """The kept buffers for one window at a time.

        Parameters
        ----------
        h, w : int
            Window rows and columns (px).

        Returns
        -------
        WindowDesign
            One window's buffers for this shape, made on the first call and returned again on
            every later one: every fill of one window of that shape overwrites them.
        """
        key = (h, w)
        if key not in self._one_window:
            self._one_window[key] = self.window_design(1, h, w)
        return self._one_window[key]

    def fill(self, out: WindowDesign, ax, ay) -> np.ndarray:
        """Compute the model of ``out.n`` windows into `out`: the one implementation of the
        model, which the batch fit and the one-window fit both call.

        Parameters
        ----------
        out : WindowDesign
            Buffers for ``n`` windows of the shape wanted (`window_design`), the windows'
            pixels in ``out.data``.
        ax, ay : floats (one window) or arrays [n]
            `design`'s ``a``: x and y offsets of each window (table samples).

        Returns
        -------
        array [n, h*w, 5]
            ``out.g``: ``(P, dP/dsx, dP/dsy, 1, pixel value)`` per pixel.
        """
        ops = _FLOATS if isinstance(ax, float) else _ARRAYS
        if self.epsf.half_width is None:
            self._fill_sinc(out, ax, ay, ops)
        else:
            self._fill_lanczos(out, ax, ay, ops)
        return out.g

    def _prepared(self, h: int, w: int) -> tuple:
        """What a fill needs per window shape, built once and kept: `_prepared_sinc` or
        `_prepared_lanczos`, and the flat indices that lay the products out as `WindowDesign.g`."""
        key = (h, w)
        if key not in self._shapes:
            if self.epsf.half_width is None:
                prep, positions = self._prepared_sinc(h, w)
            else:
                prep, positions = self._prepared_lanczos(h, w)
            ones = np.full(h * w, 4 * h * w)
            data = 4 * h * w + 1 + np.arange(h * w)
            layout = np.stack([p.ravel() for p in positions] + [ones, data], axis=1)
            self._shapes[key] = (*prep, layout)
        return self._shapes[key]

    def _prepared_sinc(self, h: int, w: int) -> tuple:
        """Plain sinc: the square zero-padded table, the kernel basis for both axes, the flat
        indices that gather the kernel matrices' rows from the kernel at every sample, and where
        ``P``, ``dP/dsx`` and ``dP/dsy`` land in the products."""
        m, table = self.m, self.epsf.samples
        rows, cols = table.shape
        size = max(rows, cols)
        padded = np.zeros((size, size))
        padded[:rows, :cols] = table
        lead = (max(h, w) - 1) * m
        j = np.arange(-lead, size)
        basis = _both_axes(_sinc_basis(j.astype(float), m))
        # the kernel flat over (kind, axis, sample), kind = (w, dw/dstar): row (kind, r) of
        # the y kernel matrix is the y kernel at samples lead + k - r m (k = 0 .. size - 1)
        n_j, k = len(j), np.arange(size)
        rows_y = [(2 * kind + 1) * n_j + lead + k - r * m for kind in (0, 1) for r in range(h)]
        rows_x = [2 * kind * n_j + lead + k - c * m for kind in (0, 1) for c in range(w)]
        # products [(a, r), (b, c)]: y kernel or derivative a, x kernel or derivative b
        r_, c_ = np.arange(h)[:, None], np.arange(w)[None, :]
        positions = [(a * h + r_) * 2 * w + b * w + c_ for a, b in ((0, 0), (0, 1), (1, 0))]
        return (padded, basis, np.array(rows_y), np.array(rows_x)), positions

    def _prepared_lanczos(self, h: int, w: int) -> tuple:
        """Lanczos: a view of the zero-padded table, expanded, whose element ``start`` is the
        window's samples ``[r, i, (c, j)]`` (window row r, y tap i, window column c, x tap j)
        for the window's first tap at ``start = row * n_col + col``, the bounds that keep every
        tap inside the padding, the kernel basis for both axes, and where ``P``, ``dP/dsx`` and
        ``dP/dsy`` land in the products."""
        m, table = self.m, self.epsf.samples
        rows, cols = table.shape
        r = math.ceil(self.epsf.half_width)
        t = 2 * r
        pad = (max(h, w) - 1) * m + t
        padded = np.zeros((rows + 2 * pad, cols + 2 * pad))
        padded[pad : pad + rows, pad : pad + cols] = table
        # view[row, col, c, i] = padded[row, col + c m + i]; expanded[row * n_col + col] is
        # view[row, col] flattened, so that a window row's samples are contiguous
        s0, s1 = padded.strides
        view = np.lib.stride_tricks.as_strided(
            padded,
            shape=(padded.shape[0], padded.shape[1] - (w - 1) * m - t + 1, w, t),
            strides=(s0, s1, m * s1, s1),
            writeable=False,
        )
        n_col = view.shape[1]
        expanded = np.ascontiguousarray(view).reshape(-1, w * t)
        e0, e1 = expanded.strides
        blocks = np.lib.stride_tricks.as_strided(
            expanded,
            shape=(len(expanded) - ((h - 1) * m + t - 1) * n_col, h, t, w * t),
            strides=(e0, m * n_col * e0, n_col * e0, e1),
            writeable=False,
        )
        # the first tap of a window at table sample base + q, q = 1 - r ..., bases kept inside
        # [lo, hi] so that every tap stays inside the padding
        lo = r - 1 - pad
        hi_x, hi_y = cols + pad - 1 - r - (w - 1) * m, rows + pad - 1 - r - (h - 1) * m
        taps = np.arange(1 - r, r + 1).astype(float)
        basis = _both_axes(_lanczos_basis(taps, self.epsf.half_width, m))
        # products [(r, a, c), b]: y kernel or derivative a, x kernel or derivative b
        r_, c_ = np.arange(h)[:, None], np.arange(w)[None, :]
        positions = [((r_ * 2 + a) * w + c_) * 2 + b for a, b in ((0, 0), (0, 1), (1, 0))]
        bounds = (lo, hi_x, hi_y, pad + 1 - r, n_col)
        return (blocks, bounds, basis), positions

    def _fill_sinc(self, out: WindowDesign, ax, ay, ops: _Arithmetic) -> None:
        """`fill` for the plain sinc kernel: the kernel and its derivative at every table sample
        from one basis product, the kernel matrices' rows gathered from them (pixels ``M``
        samples apart), then ``[K_y; dK_y] @ table @ [K_x; dK_x]^T``."""
        padded, basis = out.prepared[:2]
        num_flat, num_k, num_dk, num_mk, x, x_col, tmp, kernel, kernel_flat = out.scratch[:9]
        ky, ky_flat, kyt, kyt_flat, kx, kx_t, rows_y, rows_x = out.scratch[9:]
        coef = np.array([*_sinc_terms(ax, ops), *_sinc_terms(ay, ops)]).T
        coef.reshape(out.n, 8).dot(basis, out=num_flat)  # per axis: numerators and x
        np.divide(num_mk, x, out=tmp)
        np.add(num_dk, tmp, out=num_dk)
        np.divide(num_k, x_col, out=kernel)  # star, kind (w, dw/dstar), axis, sample
        kernel_flat.take(rows_y, out=ky, mode="clip")  # "raise" would copy via a buffer
        ky_flat.dot(padded, out=kyt_flat)
        kernel_flat.take(rows_x, out=kx, mode="clip")
        _stacked_product(kyt, kx_t, out.products)
        out.flat_all.take(out.layout, out=out.g, mode="clip")

    def _fill_lanczos(self, out: WindowDesign, ax, ay, ops: _Arithmetic) -> None:
        """`fill` for the Lanczos kernel: ``2 ceil(a)`` taps per axis at ``floor(a) + q``, their
        values and derivatives from one basis product of four per-star sine-cosine products,
        then the table samples of the window, weighted by the y taps, then by the x taps."""
        blocks, (lo, hi_x, hi_y, shift, n_col), basis = out.prepared[:3]
        num_flat, num_w, num_dw, num_dx, x, x2, x2_col, tmp, kernel, ky, kx_t, t1, t1_flat = (
            out.scratch
        )
        hw = self.epsf.half_width
        terms_x, bx = _lanczos_terms(ax, hw, ops)
        terms_y, by = _lanczos_terms(ay, hw, ops)
        coef = np.array([*terms_x, *terms_y]).T
        coef.reshape(out.n, 12).dot(basis, out=num_flat)  # (numerators, x) per axis
        np.divide(num_dx, x, out=tmp)
        np.add(num_dw, tmp, out=num_dw)
        np.multiply(x, x, out=x2)
        np.divide(num_w, x2_col, out=kernel)  # star, kind (w, dw/dstar), axis, tap
        if hw != math.ceil(hw):
            kernel *= (np.abs(x) < hw)[:, None]
        col = ops.minimum(ops.maximum(bx, lo), hi_x) + shift
        row = ops.minimum(ops.maximum(by, lo), hi_y) + shift
        window = blocks[ops.index(row * n_col + col)]  # [n, h, t, (c, j)], or [h, t, (c, j)]
        np.matmul(ky, window, out=t1)  # [n, r, a, (c, j)]
        _stacked_product(t1_flat, kx_t, out.products)
        out.flat_all.take(out.layout, out=out.g, mode="clip")  # "raise" would copy via a buffer


def _stacked_product(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """``out = a @ b`` over a stack of windows (arrays [n, ., .]); one window by `dot`, which
    costs half of `matmul`'s call on these small matrices."""
    if len(a) == 1:
        a[0].dot(b[0], out=out[0])
    else:
        np.matmul(a, b, out=out)


def _kernel_buffers(n: int, samples: int) -> dict:
    """The buffers both kernels compute in, for ``n`` windows and ``samples`` kernel samples
    (or taps) per axis: the basis product ``[n, (numerators..., x), axis, sample]``, a
    temporary ``[n, axis, sample]`` and the kernel ``[n, kind (w, dw/dstar), axis, sample]``."""
    return {
        "num": np.empty((n, 4, 2, samples)),
        "tmp": np.empty((n, 2, samples)),
        "kernel": np.empty((n, 2, 2, samples)),
    }


def _basis_product_views(num: np.ndarray) -> tuple:
    """The basis product ``num`` (`_kernel_buffers`) flat per window, the two numerators the
    kernel divides by its ``x`` power, the derivative's numerator, its term over ``x``, and
    ``x``."""
    return (num.reshape(len(num), -1), num[:, :2], num[:, 1], num[:, 2], num[:, 3])


def _sinc_buffers(n: int, h: int, w: int, n_j: int, size: int, rows: tuple) -> dict:
    """`WindowModel._fill_sinc`'s buffers for ``n`` windows: `_kernel_buffers` (the basis
    product's parts: ``sin / pi, -m cos, m sin / pi, x``), the y kernel matrices and them times
    the table, the x kernel matrices, and the flat indices that gather the kernel matrices of
    every window."""
    star = np.arange(n)[:, None, None] * (2 * 2 * n_j)
    return _kernel_buffers(n, n_j) | {
        "ky": np.empty((n, 2 * h, size)),
        "kyt": np.empty((n, 2 * h, size)),
        "kx": np.empty((n, 2 * w, size)),
        "rows_y": star + rows[0],
        "rows_x": star + rows[1],
    }


def _sinc_views(b: dict) -> tuple:
    """What `WindowModel._fill_sinc` writes through, in `_sinc_buffers`: the basis product
    flat and its parts, ``x`` with an axis for the kind, the temporary, the kernel and flat,
    the y kernel matrices (and flat) and them times the table (and flat), the x kernel matrices
    and their transpose, and the gathering indices."""
    num, kernel, ky, kyt, kx = b["num"], b["kernel"], b["ky"], b["kyt"], b["kx"]
    views = _basis_product_views(num) + (num[:, 3, None], b["tmp"], kernel, kernel.reshape(-1))
    views += (ky, ky.reshape(-1, ky.shape[2]), kyt, kyt.reshape(-1, kyt.shape[2]))
    return views + (kx, kx.transpose(0, 2, 1), b["rows_y"], b["rows_x"])


def _lanczos_buffers(n: int, h: int, w: int, t: int) -> dict:
    """`WindowModel._fill_lanczos`'s buffers for ``n`` windows: `_kernel_buffers` over the
    ``t`` taps, ``x^2``, and the window weighted by the y taps."""
    return _kernel_buffers(n, t) | {
        "x2": np.empty((n, 2, t)),
        "t1": np.empty((n, h, 2, w * t)),
    }


def _lanczos_views(b: dict) -> tuple:
    """What `WindowModel._fill_lanczos` writes through, in `_lanczos_buffers`: the basis
    product flat and its parts, ``x^2`` (and with an axis for the kind), the temporary, the
    kernel with its y taps and transposed x taps, and the weighted window (and by pixel)."""
    num, x2, kernel, t1 = b["num"], b["x2"], b["kernel"], b["t1"]
    views = _basis_product_views(num) + (x2, x2[:, None], b["tmp"], kernel)
    views += (kernel[:, None, :, 1], kernel[:, :, 0].transpose(0, 2, 1), t1)
    return views + (np.reshape(t1, (len(t1), -1, kernel.shape[-1]), copy=False),)
