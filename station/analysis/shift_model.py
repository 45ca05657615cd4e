"""The model of a star window in the shift fit (Cao et al. eq. 11): the unit-flux ePSF of one
sampled table (`epsf_resample.SampledEpsf`) and its derivatives by the star position, for a batch
of windows or for one window at a time in kept buffers. The values are those of
`epsf_resample.render` (separable windowed sinc, eq. 9), computed from a few per-star sines and
cosines: with ``x = a - j`` (``a`` per star, ``j`` integer), ``sin(pi x) = (-1)^j sin(pi a)``.
"""

from __future__ import annotations

import math

import numpy as np

from station.analysis.epsf_resample import SampledEpsf
from station.errors import AnalysisError


def _block_diagonal(basis: np.ndarray) -> np.ndarray:
    """``[[basis, 0], [0, basis]]``: one axis's coefficients-to-kernel map for both axes at once
    (x coefficients, then y; x kernel, then y)."""
    k, n = basis.shape
    out = np.zeros((2 * k, 2 * n))
    out[:k, :n] = basis
    out[k:, n:] = basis
    return out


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
    sinc: every sample). One-window designs (`prepared_one`) work in buffers kept per window
    shape: one model must not serve single windows in several threads at once."""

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
        """Per window shape: the expanded padded table, row offsets, base bounds and kernel basis
        (Lanczos), or the square zero-padded table and the sliding kernel's samples (plain sinc)."""
        key = (h, w)
        if key in self._shapes:
            return self._shapes[key]
        m, table = self.m, self.epsf.samples
        rows, cols = table.shape
        if self.epsf.half_width is None:
            size = max(rows, cols)
            padded = np.zeros((size, size))
            padded[:rows, :cols] = table
            lead = (max(h, w) - 1) * m
            j = np.arange(-lead, size)
            prep = (padded, j.astype(float), 1.0 - 2.0 * (j % 2), lead)
        else:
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
            taps = taps.astype(float)
            basis = _lanczos_basis(taps, self.epsf.half_width, m)
            prep = (expanded, offsets, n_col, taps, lo, hi, pad + 1 - r, basis)
        self._shapes[key] = prep
        return prep

    def design(self, a: np.ndarray, h: int, w: int) -> np.ndarray:
        """Unit-flux model and its derivatives ``G [n, h*w, 4] = (P, dP/dsx, dP/dsy, 1)`` for
        ``a [n, 2] = (pixel [0, 0] - star - origin) * M`` (x, y), in table samples.

        Parameters
        ----------
        a : array [n, 2]
            Offsets (x, y) of each window's pixel [0, 0] from its star and the table origin, in
            table samples (px times the oversampling M).
        h, w : int
            Window shape (px).

        Returns
        -------
        array [n, h*w, 4]
            Per pixel (row-major): the unit-flux model P (table units), its derivatives by the
            star's x and y (per px) and 1 (the background's column).
        """
        n = len(a)
        prep = self._prepared(h, w)
        if self.epsf.half_width is None:
            padded, j, sign_j, lead = prep
            ai = np.round(a)
            fr = a - ai
            fr[np.abs(fr) < 1e-9] = 1e-9
            size = padded.shape[0]
            x = fr[:, :, None] - (j - ai[:, :, None])  # [n, 2, L]
            parity = (1.0 - 2.0 * (ai % 2))[:, :, None] * sign_j
            inv = 1.0 / x
            kap = np.empty((n, 2, 2, len(j)))  # axis, (w, dw/dstar), sample
            kap[:, :, 0] = np.sin(np.pi * fr)[:, :, None] * parity * inv * (1.0 / np.pi)
            kap[:, :, 1] = (np.cos(np.pi * fr)[:, :, None] * parity - kap[:, :, 0]) * inv
            kap[:, :, 1] *= -self.m
            s = kap.strides
            k = np.lib.stride_tricks.as_strided(
                kap[..., lead:],
                shape=(n, 2, 2, max(h, w), size),
                strides=(s[0], s[1], s[2], -self.m * s[3], s[3]),
                writeable=False,
            )
            ky = k[:, 1, :, :h].reshape(n, 2 * h, size)
            kx = k[:, 0, :, :w].reshape(n, 2 * w, size)
            out = np.matmul(ky @ padded, kx.transpose(0, 2, 1))  # [n, (a, r), (b, c)]
            g = out.reshape(n, 2, h, 2, w).transpose(0, 2, 4, 1, 3).reshape(n, h * w, 4)
        else:
            expanded, offsets, n_col, taps, lo, hi, shift, basis = prep
            hw = self.epsf.half_width
            base = np.floor(a)  # taps at floor(a) + q: x = a - floor(a) - q
            frac = np.maximum(a - base, 1e-9)
            ang = np.pi * frac
            s, c = np.sin(ang), np.cos(ang)
            ang /= hw
            sw, cw = np.sin(ang), np.cos(ang)
            coef = np.stack([s * sw, s * cw, c * sw, c * cw, frac, np.ones_like(frac)], axis=-1)
            num = (coef @ basis).reshape(n, 2, 4, -1)  # star, axis, (numerators, x), tap
            x = num[:, :, 3]
            inv = 1.0 / x
            inv2 = inv * inv
            ker = np.empty((n, 2, 2, len(taps)))  # axis, (w, dw/dstar), tap
            ker[:, :, 0] = num[:, :, 0] * inv2
            ker[:, :, 1] = (num[:, :, 1] + num[:, :, 2] * inv) * inv2
            if hw != math.ceil(hw):
                ker *= (np.abs(x) < hw)[:, :, None]
            b = np.minimum(np.maximum(base, lo), hi).astype(np.intp) + shift
            block = np.take(expanded, b[:, 1:] * n_col + b[:, :1] + offsets, axis=0)
            t = len(taps)
            t1 = ker[:, 1][:, None] @ block.reshape(n, h, t, w * t)  # [n, r, a, (c, i)]
            t2 = t1.reshape(n, h * 2 * w, t) @ ker[:, 0].transpose(0, 2, 1)
            g = t2.reshape(n, h, 2, w, 2).transpose(0, 1, 3, 2, 4).reshape(n, h * w, 4)
        g[:, :, 3] = 1.0
        return g

    def prepared_one(self, h: int, w: int) -> tuple:
        """Per window shape, for one window at a time: the design function (`_design_one_sinc` or
        `_design_one_lanczos`), its constants (the batch constants, the basis that gives both
        axes' kernel numerators and offsets from a few per-axis scalars in one product, and the
        buffers the model is computed in: ``buf``, the model values, then 1, then the window,
        with the flat indices ``gidx`` that lay it out as ``[P, dP/dsx, dP/dsy, 1, d]`` per
        pixel, and the design itself), the window's part of ``buf`` and a buffer for the weighted
        transposed design. The buffers are overwritten by every call: a `ShiftFitter` must not
        fit single windows in several threads at once.

        Parameters
        ----------
        h, w : int
            Window shape (px).

        Returns
        -------
        tuple
            ``(design, consts, data, g_w)``: ``design(consts, ax, ay) -> [h*w, 5]`` (the
            columns P, dP/dsx, dP/dsy, 1 and the window's pixels, for the offsets ``ax, ay`` in
            table samples), its constants, the window's buffer ``[h*w]`` (ADU) to fill before
            each call, and a ``[5, h*w]`` buffer for the weighted transposed design.
        """
        key = (h, w, 1)
        if key in self._shapes:
            return self._shapes[key]
        buf = np.empty(5 * h * w + 1)
        buf[4 * h * w] = 1.0
        layout = self._one_sinc if self.epsf.half_width is None else self._one_lanczos
        design, consts, pos = layout(self._prepared(h, w), h, w, buf[: 4 * h * w])
        ones = np.full(h * w, 4 * h * w)
        data = 4 * h * w + 1 + np.arange(h * w)
        gidx = np.stack([p.ravel() for p in pos] + [ones, data], axis=1)
        g = np.empty((h * w, 5))
        one = (design, (*consts, gidx, buf, g), buf[4 * h * w + 1 :], np.empty((5, h * w)))
        self._shapes[key] = one
        return one

    def _one_sinc(self, prep: tuple, h: int, w: int, model_buf: np.ndarray) -> tuple:
        """`prepared_one`'s design, constants and flat positions of ``(P, dP/dsx, dP/dsy)`` in
        ``model_buf`` (plain sinc kernel)."""
        m = self.m
        r_, c_ = np.arange(h)[:, None], np.arange(w)[None, :]
        padded, j, sign_j, lead = prep
        size, n_j = padded.shape[0], len(j)
        k = np.arange(size)
        # (S/pi, -m C, a, 1) @ basis = (sin, -m cos) numerators and x = a - j, per axis
        zero = np.zeros(n_j)
        basis = np.array(
            [
                [sign_j, zero, zero],
                [zero, sign_j, zero],
                [zero, zero, zero + 1.0],
                [zero, zero, -j],
            ]
        ).reshape(4, 3 * n_j)
        basis = _block_diagonal(basis)  # both axes in one product
        kap = np.empty((2, 2, n_j))  # kind (w, dw/dstar), axis, sample
        # kappa flat over (kind, axis, sample): K[kind, c, k] = kappa[lead + k - c m]
        rows_y = [(2 * kind + 1) * n_j + lead + k - r * m for kind in (0, 1) for r in range(h)]
        rows_x = [2 * kind * n_j + lead + k - c * m for kind in (0, 1) for c in range(w)]
        # out [(a, r), (b, c)] flat
        pos = [(a * h + r_) * 2 * w + b * w + c_ for a, b in ((0, 0), (0, 1), (1, 0))]
        out = model_buf.reshape(2 * h, 2 * w)
        design = self._design_one_sinc
        # scratch: the basis product [axis, (sin, -m cos, x), sample] and the y kernel matrix
        # times the table
        num = np.empty((2, 3, n_j))
        consts = (padded, basis, num.ravel(), num[:, 0], num[:, 1], num[:, 2])
        consts += (kap[0], kap[1], kap.ravel())
        consts += (np.array(rows_y), np.array(rows_x), np.empty((2 * h, size)), out)
        return design, consts, pos

    def _one_lanczos(self, prep: tuple, h: int, w: int, model_buf: np.ndarray) -> tuple:
        """`_one_sinc` for the Lanczos kernel."""
        m = self.m
        r_, c_ = np.arange(h)[:, None], np.arange(w)[None, :]
        t = len(prep[3])
        ker = np.empty((2, 2, t))  # axis, kind (w, dw/dstar), tap
        # block[start] [r, i, (c, j)] = expanded[start + (r m + i) n_col]: the table samples
        # of window row r, y tap i (x taps j of column c), a view
        expanded, n_col = prep[0], prep[2]
        s0, s1 = expanded.strides
        block = np.lib.stride_tricks.as_strided(
            expanded,
            shape=(len(expanded) - ((h - 1) * m + t - 1) * n_col, h, t, w * t),
            strides=(s0, m * n_col * s0, n_col * s0, s1),
            writeable=False,
        )
        t1 = np.empty((h, 2, w * t))  # [r, a, (c, j)]
        # out [(r, a, c), b] flat
        pos = [((r_ * 2 + a) * w + c_) * 2 + b for a, b in ((0, 0), (0, 1), (1, 0))]
        out = model_buf.reshape(2 * h * w, 2)
        _, _, n_col, _, lo, hi, shift, basis = prep
        hw = float(self.epsf.half_width)
        masked = hw != math.ceil(hw)  # taps beyond the half-width are zeroed
        design = self._design_one_lanczos
        # scratch: the basis product [axis, (numerators, x), tap], x^2 and a temporary
        num = np.empty((2, 4, t))
        x2 = np.empty((2, t))
        basis = _block_diagonal(basis)  # both axes in one product
        consts = (basis, num.ravel(), num[:, :2], num[:, 1], num[:, 2], num[:, 3])
        consts += (x2, x2[:, None], np.empty((2, t)), ker, ker[1], ker[0].T, block, t1)
        consts += (t1.reshape(2 * h * w, t), out, n_col, lo, int(hi[0]), int(hi[1]), shift)
        consts += (hw, masked)
        return design, consts, pos

    def _design_one_sinc(self, consts: tuple, ax: float, ay: float) -> np.ndarray:
        """`design` for one window at ``(ax, ay)`` (table samples), plain sinc kernel, with the
        window as a fifth column: ``[h*w, 5]`` (the window is the one last put in the buffer by
        `fit_one`); ``consts`` from `prepared_one`. The arrays are computed into its buffers
        where numpy allows (a numpy call with ``out=`` costs less than one that allocates)."""
        padded, basis, num, n_sin, n_cos, x, w, dw, flat = consts[:9]
        rows_y, rows_x, ky_table, out, gidx, buf, g = consts[9:]
        m = self.m
        ix, iy = round(ax), round(ay)
        if abs(ax - ix) < 1e-9:
            ax = ix + 1e-9
        if abs(ay - iy) < 1e-9:
            ay = iy + 1e-9
        fx, fy = ax - ix, ay - iy
        px, py = 1.0 - 2.0 * (ix % 2), 1.0 - 2.0 * (iy % 2)
        sx_, cx_ = math.sin(math.pi * fx) * px, math.cos(math.pi * fx) * px
        sy_, cy_ = math.sin(math.pi * fy) * py, math.cos(math.pi * fy) * py
        coef = np.array([sx_ / math.pi, -m * cx_, ax, 1.0, sy_ / math.pi, -m * cy_, ay, 1.0])
        coef.dot(basis, out=num)  # axis, (sin, -m cos, x), sample
        np.divide(n_sin, x, out=w)
        np.multiply(w, m, out=dw)
        np.add(dw, n_cos, out=dw)
        np.divide(dw, x, out=dw)  # dw / dstar = -m (cos - w) / x
        flat[rows_y].dot(padded, out=ky_table).dot(flat[rows_x].T, out=out)
        return buf.take(gidx, out=g, mode="clip")  # mode "raise" would copy through a buffer

    def _design_one_lanczos(self, consts: tuple, ax: float, ay: float) -> np.ndarray:
        """`_design_one_sinc` for the Lanczos kernel."""
        basis, num, num_w, num_dw, num_dx, x, x2, x2_col, tmp, ker, ker_y, ker_x = consts[:12]
        block, t1, t1_flat, out, n_col, lo, hi_x, hi_y, shift, hw, masked = consts[12:23]
        gidx, buf, g = consts[23:]
        bx, by = math.floor(ax), math.floor(ay)
        fx, fy = max(ax - bx, 1e-9), max(ay - by, 1e-9)
        sx_, cx_ = math.sin(math.pi * fx), math.cos(math.pi * fx)
        sy_, cy_ = math.sin(math.pi * fy), math.cos(math.pi * fy)
        swx, cwx = math.sin(math.pi * fx / hw), math.cos(math.pi * fx / hw)
        swy, cwy = math.sin(math.pi * fy / hw), math.cos(math.pi * fy / hw)
        coef = np.array(
            [sx_ * swx, sx_ * cwx, cx_ * swx, cx_ * cwx, fx, 1.0]
            + [sy_ * swy, sy_ * cwy, cy_ * swy, cy_ * cwy, fy, 1.0]
        )
        coef.dot(basis, out=num)  # axis, (numerators, x), tap
        np.divide(num_dx, x, out=tmp)
        np.add(num_dw, tmp, out=num_dw)
        np.multiply(x, x, out=x2)
        np.divide(num_w, x2_col, out=ker)  # axis, (w, dw/dstar), tap
        if masked:
            ker *= (np.abs(x) < hw)[:, None]
        bx = min(max(bx, lo), hi_x) + shift
        by = min(max(by, lo), hi_y) + shift
        np.matmul(ker_y, block[by * n_col + bx], out=t1)
        t1_flat.dot(ker_x, out=out)
        return buf.take(gidx, out=g, mode="clip")  # mode "raise" would copy through a buffer
