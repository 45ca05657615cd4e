"""Separable windowed-sinc resampling of a sampled ePSF and the batched shift fit
(Cao et al. eq. 9, 11).

A sampled ePSF is a table ``samples[l, k]`` (row ``l`` along y, column ``k`` along x) of the
ePSF ``f(u, v)`` at ``u_k = origin_x_px + k * spacing_px``, ``v_l = origin_y_px + l * spacing_px``,
where ``(u, v)`` is a pixel centre minus the star's reference position, in px. A star whose
reference position is ``(s_x, s_y)`` (sensor px) gives pixel ``(X, Y)`` the value
``flux * f(X - s_x, Y - s_y) + background``.

Interpolation (eq. 9) is separable: ``f(u, v) = sum_kl samples[l, k] w(u - u_k) w(v - v_l)`` with
``w(t) = sinc(t / h) * taper(t)``; ``taper`` is a Lanczos window of ``half_width`` samples, or 1
(the paper's sinc, truncated by the table) when ``half_width`` is None.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from station.errors import AnalysisError


@dataclass(frozen=True)
class SampledEpsf:
    """The table and its grid (px, relative to the star's reference position)."""

    samples: np.ndarray  # float [rows, cols]
    origin_x_px: float
    origin_y_px: float
    spacing_px: float
    half_width: float | None = None  # Lanczos half-width in samples; None = plain sinc


def _sinc_and_derivative(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sinc(x) = sin(pi x) / (pi x) and its derivative d/dx."""
    s = np.sinc(x)
    small = np.abs(x) < 1e-6
    safe = np.where(small, 1.0, x)
    ds = np.where(small, -(np.pi**2) * x / 3.0, (np.cos(np.pi * x) - s) / safe)
    return s, ds


def kernel_weights(
    t_px: np.ndarray, spacing_px: float, half_width: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Kernel ``w(t)`` and ``dw/dt`` (per px) at offsets ``t_px`` (px), grid of ``spacing_px``."""
    x = t_px / spacing_px
    s, ds = _sinc_and_derivative(x)
    if half_width is None:
        return s, ds / spacing_px
    a = float(half_width)
    inside = np.abs(x) < a
    win, dwin = _sinc_and_derivative(x / a)
    w = np.where(inside, s * win, 0.0)
    dw = np.where(inside, ds * win + s * dwin / a, 0.0)
    return w, dw / spacing_px


def kernel_matrices(
    pix_px: np.ndarray,
    star_px: np.ndarray,
    origin_px: float,
    spacing_px: float,
    n_samples: int,
    half_width: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Kernel matrix ``K[n, p, k] = w(pix[n, p] - star[n] - u_k)`` and ``dK/dstar`` (per px).

    ``pix_px [n, p]``: sensor coordinates of the window's pixel centres along one axis, one px
    apart (``1 / spacing_px`` must be an integer); ``star_px [n]``: star reference position.
    Fast form: with ``x = t / h = a - j`` (``a`` per star, ``j`` integer), ``sin(pi x) =
    (-1)^j sin(pi a)``, so one sine and cosine per star give the whole matrix.
    """
    m = round(1.0 / spacing_px)
    n, n_pix = pix_px.shape
    if abs(m * spacing_px - 1.0) > 1e-9 or n_pix > 1 and np.any(np.diff(pix_px, axis=1) != 1):
        u_k = origin_px + spacing_px * np.arange(n_samples)
        t = pix_px[:, :, None] - star_px[:, None, None] - u_k[None, None, :]
        w, dw = kernel_weights(t, spacing_px, half_width)
        return w, -dw
    a = (pix_px[:, 0] - star_px - origin_px) * m
    # Row c of K is row 0 shifted by c * m samples: evaluate the kernel once per star on
    # x = a - j, j = -(n_pix - 1) m ... n_samples - 1, and view K as a strided window of it.
    # sin(pi (a - j)) = (-1)^j sin(pi a): sines of the fractional part only, exact signs.
    a_int = np.round(a)
    a_frac = a - a_int
    a_frac = np.where(np.abs(a_frac) < 1e-9, 1e-9, a_frac)
    lead = (n_pix - 1) * m
    j = np.arange(-lead, n_samples, dtype=float)
    x = a_frac[:, None] - (j[None, :] - a_int[:, None])
    parity = 1.0 - 2.0 * (np.abs(a_int) % 2)
    sign_j = 1.0 - 2.0 * (np.arange(-lead, n_samples) % 2)
    inv = 1.0 / x
    sin_x = (np.sin(np.pi * a_frac) * parity)[:, None] * sign_j
    cos_x = (np.cos(np.pi * a_frac) * parity)[:, None] * sign_j
    w = sin_x * inv * (1.0 / np.pi)
    dw = (cos_x - w) * inv
    if half_width is not None:
        aw = float(half_width)
        sin_w = np.sin(np.pi * x / aw)
        win = sin_w * inv * (aw / np.pi)
        dwin = (np.cos(np.pi * x / aw) - win) * inv
        inside = np.abs(x) < aw
        dw = np.where(inside, dw * win + w * dwin, 0.0)
        w = np.where(inside, w * win, 0.0)
    dw *= -m
    return _sliding(w, n_pix, n_samples, m), _sliding(dw, n_pix, n_samples, m)


def _sliding(kappa: np.ndarray, n_pix: int, n_samples: int, m: int) -> np.ndarray:
    """``K[n, c, k] = kappa[n, k - c m + (n_pix - 1) m]`` as a read-only strided view."""
    kappa = np.ascontiguousarray(kappa)
    s0, s1 = kappa.strides
    base = kappa[:, (n_pix - 1) * m :]
    return np.lib.stride_tricks.as_strided(
        base,
        shape=(kappa.shape[0], n_pix, n_samples),
        strides=(s0, -m * s1, s1),
        writeable=False,
    )


def render(
    epsf: SampledEpsf,
    x_pix: np.ndarray,
    y_pix: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    derivatives: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Unit-flux model ``P[n, rows, cols]`` and ``dP/dsx``, ``dP/dsy`` for stars at ``(sx, sy)``.

    ``x_pix [n, cols]``, ``y_pix [n, rows]``: sensor coordinates of each window's pixel centres.
    """
    rows_t, cols_t = epsf.samples.shape
    kx, dkx = kernel_matrices(x_pix, sx, epsf.origin_x_px, epsf.spacing_px, cols_t, epsf.half_width)
    ky, dky = kernel_matrices(y_pix, sy, epsf.origin_y_px, epsf.spacing_px, rows_t, epsf.half_width)
    n, h = ky.shape[:2]
    w = kx.shape[1]
    if not derivatives:
        a = (np.ascontiguousarray(ky).reshape(n * h, rows_t) @ epsf.samples).reshape(n, h, cols_t)
        return np.matmul(a, kx.transpose(0, 2, 1)), None, None
    kyy = np.concatenate([ky, dky], axis=1)  # [n, 2h, rows_t]
    ab = (kyy.reshape(n * 2 * h, rows_t) @ epsf.samples).reshape(n, 2 * h, cols_t)
    kxx = np.concatenate([kx, dkx], axis=1).transpose(0, 2, 1)  # [n, cols_t, 2w]
    out = np.matmul(ab, kxx)  # [[P, Px], [Py, -]]
    return out[:, :h, :w], out[:, :h, w:], out[:, h:, :w]


def solve_regularised(hess: np.ndarray, grad: np.ndarray | None) -> np.ndarray:
    """Batched ``hess^-1 grad`` (or ``hess^-1`` when ``grad`` is None) with a 1e-12 relative
    ridge so that an empty window (singular normal matrix) gives a finite, flagged result."""
    k = hess.shape[-1]
    scale = np.trace(hess, axis1=1, axis2=2) / k
    ridge = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0) * 1e-12
    h = np.nan_to_num(hess) + ridge[:, None, None] * np.eye(k)
    if grad is None:
        return np.linalg.inv(h)
    return np.linalg.solve(h, np.nan_to_num(grad)[:, :, None])[:, :, 0]


STOP_SIGMA = 0.05  # a star stops when its step is below this fraction of its standard error
REWEIGHT_STEPS = 3  # IRLS: weights from the model after each of the first steps, then held
SMALL_BATCH = 4  # batches up to this size are fitted star by star (`ShiftFitter.fit_one`)
_EYE4 = np.eye(4)
_FLOAT_MAX = float(np.finfo(float).max)


def _floats(value, n: int) -> list[float]:
    """A scalar or [n] array as n Python floats."""
    if isinstance(value, (int, float)):
        return [float(value)] * n
    a = np.asarray(value, float)
    if a.ndim == 0:
        return [float(a)] * n
    return a.tolist() if a.shape == (n,) else np.broadcast_to(a, (n,)).tolist()


def _cholesky4(a, sqrt):
    """Cholesky factor ``L`` (``L L^T = A``) of a symmetric 4 x 4 matrix from its upper triangle
    ``a = (a00, a01, a02, a03, a11, a12, a13, a22, a23, a33)`` (floats, or arrays over a batch):
    ``L``'s lower triangle ``(l00, l10, l20, l30, l11, l21, l31, l22, l32, l33)`` and the four
    pivots (all > 0 when the matrix is numerically positive definite; for the others `np.sqrt`
    gives NaN and `math.sqrt` raises)."""
    a00, a01, a02, a03, a11, a12, a13, a22, a23, a33 = a
    p0 = a00
    l00 = sqrt(p0)
    l10, l20, l30 = a01 / l00, a02 / l00, a03 / l00
    p1 = a11 - l10 * l10
    l11 = sqrt(p1)
    l21, l31 = (a12 - l20 * l10) / l11, (a13 - l30 * l10) / l11
    p2 = a22 - l20 * l20 - l21 * l21
    l22 = sqrt(p2)
    l32 = (a23 - l30 * l20 - l31 * l21) / l22
    p3 = a33 - l30 * l30 - l31 * l31 - l32 * l32
    l33 = sqrt(p3)
    return (l00, l10, l20, l30, l11, l21, l31, l22, l32, l33), (p0, p1, p2, p3)


def _cholesky_inverse4(low):
    """``A^-1`` from `_cholesky4`'s factor ``low``: its upper triangle in the order of ``a``."""
    l00, l10, l20, l30, l11, l21, l31, l22, l32, l33 = low
    # M = L^-1 (lower triangular), inverse = M^T M
    m00, m11, m22, m33 = 1.0 / l00, 1.0 / l11, 1.0 / l22, 1.0 / l33
    m10 = -l10 * m00 * m11
    m21 = -l21 * m11 * m22
    m20 = -(l20 * m00 + l21 * m10) * m22
    m32 = -l32 * m22 * m33
    m31 = -(l31 * m11 + l32 * m21) * m33
    m30 = -(l30 * m00 + l31 * m10 + l32 * m20) * m33
    return (
        m00 * m00 + m10 * m10 + m20 * m20 + m30 * m30,
        m10 * m11 + m20 * m21 + m30 * m31,
        m20 * m22 + m30 * m32,
        m30 * m33,
        m11 * m11 + m21 * m21 + m31 * m31,
        m21 * m22 + m31 * m32,
        m31 * m33,
        m22 * m22 + m32 * m32,
        m32 * m33,
        m33 * m33,
    )


_UPPER = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3)]


def _solve4(normal: list[float]) -> tuple:
    """One Gauss-Newton step of `ShiftFitter.fit_one` from its normal matrix ``normal`` (the
    5 x 5 ``[G d]^T W [G d]`` flattened, Python floats: ``A = G^T W G``, ``b = G^T W d``) with the
    batch fit's ridge (1e-12 of ``A[3, 3]`` on the diagonal), by Cholesky in Python floats (a
    LAPACK call costs more for one 4 x 4; `np.linalg.inv` when ``A`` is not numerically positive
    definite). Returns ``c = A^-1 b`` (4 floats), ``(A^-1)[1, 1]``, ``(A^-1)[2, 2]`` and the
    upper triangle of ``A^-1`` as a callable (only the last step needs it). The factorisation is
    `_cholesky4`'s, written out: its call and tuples cost a third of this function."""
    a00, a01, a02, a03, b0, _, a11, a12, a13, b1, _, _, a22, a23, b2, _, _, _, a33, b3 = normal[:20]
    r = a33 * 1e-12
    p0 = a00 + r
    if p0 > 0:
        l00 = math.sqrt(p0)
        l10, l20, l30 = a01 / l00, a02 / l00, a03 / l00
        p1 = a11 + r - l10 * l10
        if p1 > 0:
            l11 = math.sqrt(p1)
            l21, l31 = (a12 - l20 * l10) / l11, (a13 - l30 * l10) / l11
            p2 = a22 + r - l20 * l20 - l21 * l21
            if p2 > 0:
                l22 = math.sqrt(p2)
                l32 = (a23 - l30 * l20 - l31 * l21) / l22
                p3 = a33 + r - l30 * l30 - l31 * l31 - l32 * l32
    if not (p0 > 0 and p1 > 0 and p2 > 0 and p3 > 0):
        inv = np.linalg.inv(np.array(normal).reshape(5, 5)[:4, :4] + r * _EYE4)
        upper = tuple(inv[i, j] for i, j in _UPPER)
        return inv.dot([b0, b1, b2, b3]).tolist(), upper[4], upper[7], lambda: upper
    l33 = math.sqrt(p3)
    m00, m11, m22, m33 = 1.0 / l00, 1.0 / l11, 1.0 / l22, 1.0 / l33
    # L y = b, then L^T c = y
    y0 = b0 * m00
    y1 = (b1 - l10 * y0) * m11
    y2 = (b2 - l20 * y0 - l21 * y1) * m22
    y3 = (b3 - l30 * y0 - l31 * y1 - l32 * y2) * m33
    c3 = y3 * m33
    c2 = (y2 - l32 * c3) * m22
    c1 = (y1 - l21 * c2 - l31 * c3) * m11
    c0 = (y0 - l10 * c1 - l20 * c2 - l30 * c3) * m00
    # rows 1 and 2 of M = L^-1 give the diagonal of A^-1 = M^T M there
    m21 = -l21 * m11 * m22
    m32 = -l32 * m22 * m33
    m31 = -(l31 * m11 + l32 * m21) * m33
    i11 = m11 * m11 + m21 * m21 + m31 * m31
    i22 = m22 * m22 + m32 * m32
    low = (l00, l10, l20, l30, l11, l21, l31, l22, l32, l33)
    return (c0, c1, c2, c3), i11, i22, lambda: _cholesky_inverse4(low)


def _inverse4_batch(hess: np.ndarray) -> np.ndarray:
    """Inverse of each symmetric 4 x 4 ``hess [n, 4, 4]`` plus a ridge of 1e-12 of its [3, 3]
    element on the diagonal: vectorised Cholesky (a batched LAPACK inverse costs more per
    4 x 4), `np.linalg.inv` for the matrices that are not positive definite."""
    ridge = hess[:, 3, 3] * 1e-12
    a = [hess[:, i, j] + ridge if i == j else hess[:, i, j] for i, j in _UPPER]
    with np.errstate(invalid="ignore", divide="ignore"):
        low, piv = _cholesky4(a, np.sqrt)
        upper = _cholesky_inverse4(low)
    inv = np.empty_like(hess)
    for (i, j), v in zip(_UPPER, upper, strict=True):
        inv[:, i, j] = v
        inv[:, j, i] = v
    bad = ~((piv[0] > 0) & (piv[1] > 0) & (piv[2] > 0) & (piv[3] > 0))
    if bad.any():
        inv[bad] = np.linalg.inv(hess[bad] + ridge[bad, None, None] * _EYE4)
    return inv


def _clipped_ratio(num: float, den: float) -> float:
    """``num / den`` clipped to [-0.5, 0.5] with IEEE semantics (NaN gives -0.5), as the batch
    fit's ``fmin(fmax(num / den, -0.5), 0.5)``."""
    if den != 0.0:
        r = num / den
    elif num == 0.0 or num != num:
        return -0.5
    else:
        r = math.copysign(math.inf, num) * math.copysign(1.0, den)
    if r != r:
        return -0.5
    return min(max(r, -0.5), 0.5)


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


@dataclass(frozen=True)
class ShiftFit:
    """Batched fit result: star reference positions (sensor px), flux, background, covariance."""

    sx: np.ndarray  # [n]
    sy: np.ndarray  # [n]
    flux: np.ndarray  # [n], sum-normalised units of the table (window ADU for a unit-sum ePSF)
    background: np.ndarray  # [n], ADU per pixel
    cov: np.ndarray  # [n, 4, 4] over (flux, background, sx, sy)
    chi2: np.ndarray  # [n] weighted residual sum of squares
    converged: np.ndarray  # [n] bool
    iterations: np.ndarray  # [n] Gauss-Newton steps taken


class ShiftFitter:
    """The shift fit (eq. 11) against one sampled ePSF, batched, with everything that depends
    only on the table prepared once and kept: per window shape, the zero-padded table expanded
    so that the samples a window row needs are contiguous (Lanczos kernel: each pixel needs
    ``2 ceil(a)`` samples per axis; ``w * 2 ceil(a)`` times the padded table's memory, 15 MB for
    5 x 5 windows on a 16x table), or the sliding kernel rows (plain sinc: every sample). Build
    one per table and reuse it; the model and its derivatives are exactly those of `render`.
    One-window fits (`fit_one`) work in buffers kept per window shape: one fitter (and the
    centroider that holds it) must not fit single windows in several threads at once; build
    one per thread."""

    def __init__(self, epsf: SampledEpsf) -> None:
        m = round(1.0 / epsf.spacing_px)
        if m < 1 or abs(m * epsf.spacing_px - 1.0) > 1e-9:
            raise AnalysisError(
                f"ePSF table spacing {epsf.spacing_px} px is not 1/M px with M an integer; "
                "build the reference from an M x M grid."
            )
        self.epsf = epsf
        self.m = m
        self._origin_px = np.array([epsf.origin_x_px, epsf.origin_y_px])
        self._shapes: dict[tuple[int, int], tuple] = {}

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
        ``a [n, 2] = (pixel [0, 0] - star - origin) * M`` (x, y), in table samples."""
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

    def _prepared_one(self, h: int, w: int) -> tuple:
        """Per window shape, for one window at a time: the design function (`_design_one_sinc` or
        `_design_one_lanczos`), its constants (the batch constants, the basis that gives both
        axes' kernel numerators and offsets from a few per-axis scalars in one product, and the
        buffers the model is computed in: ``buf``, the model values, then 1, then the window,
        with the flat indices ``gidx`` that lay it out as ``[P, dP/dsx, dP/dsy, 1, d]`` per
        pixel, and the design itself), the window's part of ``buf`` and a buffer for the weighted
        transposed design. The buffers are overwritten by every call: a `ShiftFitter` must not
        fit single windows in several threads at once."""
        key = (h, w, 1)
        if key in self._shapes:
            return self._shapes[key]
        prep = self._prepared(h, w)
        m = self.m
        r_, c_ = np.arange(h)[:, None], np.arange(w)[None, :]
        buf = np.empty(5 * h * w + 1)
        buf[4 * h * w] = 1.0
        if self.epsf.half_width is None:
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
            out = buf[: 4 * h * w].reshape(2 * h, 2 * w)
            design = self._design_one_sinc
            # scratch: the basis product [axis, (sin, -m cos, x), sample] and the y kernel matrix
            # times the table
            num = np.empty((2, 3, n_j))
            consts = (padded, basis, num.ravel(), num[:, 0], num[:, 1], num[:, 2])
            consts += (kap[0], kap[1], kap.ravel())
            consts += (np.array(rows_y), np.array(rows_x), np.empty((2 * h, size)), out)
        else:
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
            out = buf[: 4 * h * w].reshape(2 * h * w, 2)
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
        ones = np.full(h * w, 4 * h * w)
        data = 4 * h * w + 1 + np.arange(h * w)
        gidx = np.stack([p.ravel() for p in pos] + [ones, data], axis=1)
        g = np.empty((h * w, 5))
        one = (design, (*consts, gidx, buf, g), buf[4 * h * w + 1 :], np.empty((5, h * w)))
        self._shapes[key] = one
        return one

    def _design_one_sinc(self, consts: tuple, ax: float, ay: float) -> np.ndarray:
        """`design` for one window at ``(ax, ay)`` (table samples), plain sinc kernel, with the
        window as a fifth column: ``[h*w, 5]`` (the window is the one last put in the buffer by
        `fit_one`); ``consts`` from `_prepared_one`. The arrays are computed into its buffers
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

    def fit_one(
        self, d, col0, row0, sx, sy, variance_fn=None, n_iter: int = 10, tol_px: float = 1e-4
    ) -> tuple:
        """`fit` of one window ``d [h, w]``, its scalar parts in Python floats: the same
        steps, stops and results as the batch (to rounding). Returns ``(sx, sy, flux,
        background, chi2, converged, iterations)`` as floats and ``cov [4, 4]`` as lists
        (NaN or infinite where the flux is 0, as in the batch)."""
        h, w = d.shape
        m = self.m
        # data: the design's fifth column; g_w: the design's transpose times the weights
        design, consts, data, g_w = self._prepared_one(h, w)
        data[:] = d.ravel()
        a0x = (col0 - self.epsf.origin_x_px) * m
        a0y = (row0 - self.epsf.origin_y_px) * m
        weighted = variance_fn is not None
        dof = max(h * w - 4, 1)
        var = None  # pixel variances of the weights; the first step is unweighted
        prev_x = prev_y = 0.0
        n_iter = max(n_iter, 1)
        for it in range(n_iter):
            g = design(consts, a0x - sx * m, a0y - sy * m)  # [P, Px, Py, 1, d]
            g_t = g.T if var is None else np.divide(g.T, var, out=g_w)
            normal = g_t.dot(g).ravel().tolist()
            (c0, c1, c2, c3), i11, i22, inverse = _solve4(normal)
            rx, ry = _clipped_ratio(c1, c0), _clipped_ratio(c2, c0)
            if it:
                back = abs(prev_x)
                if rx * prev_x < -0.0625 * back * back:
                    rx = rx * back / (back + abs(rx) + 1e-300)
                back = abs(prev_y)
                if ry * prev_y < -0.0625 * back * back:
                    ry = ry * back / (back + abs(ry) + 1e-300)
            sx, sy = sx + rx, sy + ry
            # the linearised model at the new shift, with (P, Px, Py, 1, d) . this = d - model
            step_coef = [-c0, -c0 * rx, -c0 * ry, -c3, 1.0]
            var_s = i11 if i11 >= i22 else i22
            if not weighted:
                resid = g.dot(step_coef)
                chi2 = float(resid.dot(resid))
                var_s *= chi2 / dof
            root = math.sqrt(var_s) if var_s >= 0.0 else math.nan
            sig = root / abs(c0) if c0 != 0.0 else (math.inf if root > 0 else math.nan)
            step = max(abs(rx), abs(ry))
            bound = STOP_SIGMA * sig
            done = bound == bound and step < max(tol_px * 1e-2, bound)
            if weighted and var is None:
                done = False
            if done or it == n_iter - 1:
                break
            prev_x, prev_y = rx, ry
            if weighted and it < REWEIGHT_STEPS:
                # the expected value of a pixel is never below the background
                model = g.dot([c0, c0 * rx, c0 * ry, c3, 0.0])
                var = variance_fn(np.maximum(model, c3, out=model))
        if weighted:
            resid = g.dot(step_coef)
            chi2 = float((resid if var is None else resid / var).dot(resid))
        resid_var = 1.0 if weighted else chi2 / dof
        # covariance over (flux, background, sx, sy) from that over (c0, c1, c2, c3), c1 and c2
        # being c0 times the shifts
        i00, i01, i02, i03, i11, i12, i13, i22, i23, i33 = inverse()
        # (x / 0 in IEEE arithmetic where the flux is 0, as in the batch)
        f = resid_var / c0 if c0 != 0.0 else resid_var * math.copysign(math.inf, c0)
        ff = f / c0 if c0 != 0.0 else resid_var * math.inf
        cov = [
            [i00 * resid_var, i03 * resid_var, i01 * f, i02 * f],
            [i03 * resid_var, i33 * resid_var, i13 * f, i23 * f],
            [i01 * f, i13 * f, i11 * ff, i12 * ff],
            [i02 * f, i23 * f, i12 * ff, i22 * ff],
        ]
        sig0 = 0.0 if sig != sig else min(sig, _FLOAT_MAX)
        converged = step < max(tol_px, 0.1 * sig0)
        return (sx, sy, c0, c3, chi2, float(converged), float(it + 1)), cov

    def fit(
        self,
        windows: np.ndarray,
        col0: np.ndarray,
        row0: np.ndarray,
        sx0: np.ndarray,
        sy0: np.ndarray,
        variance_fn=None,
        n_iter: int = 10,
        tol_px: float = 1e-4,
        chunk: int = 256,
    ) -> ShiftFit:
        """Least squares (eq. 11) of ``flux * f(X - sx, Y - sy) + background`` to each window.

        Gauss-Newton, vectorised over the batch: every step solves the weighted linear least
        squares ``d = c0 P + c1 dP/dsx + c2 dP/dsy + c3`` at the current shift, so flux ``c0``
        and background ``c3`` are exact and the shift moves by ``(c1, c2) / c0`` (at most 0.5 px;
        a step that reverses the previous one on an axis is cut to the secant estimate).
        ``variance_fn(model_adu) -> variance_adu2`` gives weights from the model, floored at the
        fitted background (a pixel's expected value is never below it), after each of the first
        `REWEIGHT_STEPS` steps (the first step is unweighted), then held: iteratively reweighted
        least squares that cannot oscillate when the table is inexact at high SNR. None means
        unweighted, and the covariance is then scaled by the residual variance.
        ``windows [n, h, w]`` ADU; ``col0, row0 [n]``: sensor position of pixel [0, 0].
        A star stops when its step is below ``tol_px / 100`` or `STOP_SIGMA` of its standard
        error, and is ``converged`` when its last step was below ``tol_px`` or 10 % of its
        standard error. Batches are processed in chunks of ``chunk`` stars; up to `SMALL_BATCH`
        windows one at a time (same results to rounding, far fewer numpy calls).
        """
        data = np.asarray(windows, dtype=float)
        n, h, w = data.shape
        if n <= SMALL_BATCH:
            args = zip(*(_floats(v, n) for v in (col0, row0, sx0, sy0)), strict=True)
            one = [
                self.fit_one(data[i], *a, variance_fn, n_iter, tol_px) for i, a in enumerate(args)
            ]
            table = np.array([row for row, _ in one])  # sx, sy, flux, bg, chi2, conv, iter
            cov = np.array([c for _, c in one])
            t = table.T
            return ShiftFit(t[0], t[1], t[2], t[3], cov, t[4], t[5] > 0, t[6].astype(int))
        c0 = np.broadcast_to(np.asarray(col0, float), (n,))
        r0 = np.broadcast_to(np.asarray(row0, float), (n,))
        start = np.stack([np.broadcast_to(sx0, (n,)), np.broadcast_to(sy0, (n,))], axis=1)
        parts = [
            self._fit_chunk(
                data[i : i + chunk],
                np.stack([c0[i : i + chunk], r0[i : i + chunk]], axis=1),
                start[i : i + chunk].astype(float),
                variance_fn,
                n_iter,
                tol_px,
            )
            for i in range(0, n, chunk)
        ]
        if len(parts) == 1:
            return parts[0]
        return ShiftFit(*(np.concatenate(a) for a in zip(*(p.__dict__.values() for p in parts))))

    def _fit_chunk(self, data, pix0, s, variance_fn, n_iter, tol_px) -> ShiftFit:
        n, h, w = data.shape
        m = self.m
        d = data.reshape(n, h * w, 1)
        a0 = (pix0 - self._origin_px) * m
        weighted = variance_fn is not None
        coef = np.empty((n, 4))
        minv = np.empty((n, 4, 4))
        chi2 = np.empty(n)
        last_step = np.empty(n)
        sigma = np.empty(n)
        iterations = np.empty(n, int)
        dof = max(h * w - 4, 1)
        k = np.arange(n)
        s_k, a_k, d_k = s, a0, d
        w_k = None  # the first step is unweighted
        prev = np.zeros((n, 2))
        for it in range(max(n_iter, 1)):
            g = self.design(a_k - s_k * m, h, w)
            gwt = (g if w_k is None else g * w_k).transpose(0, 2, 1)
            hess = gwt @ g
            inv = _inverse4_batch(hess)  # with a 1e-12 ridge: an empty window stays finite
            c = inv @ (gwt @ d_k)  # [n, 4, 1]: (flux, flux dsx, flux dsy, background)
            raw = np.fmin(np.fmax(c[:, 1:3, 0] / c[:, :1, 0], -0.5), 0.5)  # NaN: -0.5
            if it:
                # A step that reverses the previous one on an axis (Gauss-Newton overshooting
                # on noisy data, or weights and shift feeding each other) is cut to the secant
                # estimate of where the two meet: raw * |prev| / (|prev| + |raw|).
                back = np.abs(prev)
                flip = raw * prev < -0.0625 * back * back
                step = np.where(flip, raw * back / (back + np.abs(raw) + 1e-300), raw)
            else:
                step = raw
            s_k = s_k + step
            c[:, 1:3, 0] = c[:, :1, 0] * step
            model = g @ c  # the linearised model at the new shift, [n, h*w, 1]
            resid = d_k - model
            r2 = resid * resid if w_k is None else w_k * resid * resid
            chi2_k = r2.sum(axis=(1, 2))
            var_s = np.maximum(inv[:, 1, 1], inv[:, 2, 2])
            if not weighted:
                var_s = var_s * chi2_k / dof
            sig = np.sqrt(var_s) / np.abs(c[:, 0, 0])
            step_k = np.abs(step).max(axis=1)
            done = step_k < np.maximum(tol_px * 1e-2, STOP_SIGMA * sig)
            if weighted and w_k is None:
                done[:] = False
            final = it == n_iter - 1
            if final or done.any():
                out = k if final else k[done]
                sel = slice(None) if final else done
                s[out], coef[out], minv[out] = s_k[sel], c[sel, :, 0], inv[sel]
                chi2[out] = chi2_k[sel]
                last_step[out], sigma[out], iterations[out] = step_k[sel], sig[sel], it + 1
                if final or done.all():
                    break
                keep = ~done
                k, s_k, a_k, d_k = k[keep], s_k[keep], a_k[keep], d_k[keep]
                step, model, c = step[keep], model[keep], c[keep]
                w_k = None if w_k is None else w_k[keep]
            prev = step
            if weighted and it < REWEIGHT_STEPS:
                # the expected value of a pixel is never below the background
                w_k = 1.0 / variance_fn(np.maximum(model, c[:, 3:]))
        # covariance over (flux, background, sx, sy) from that over (c0, c3, c0 dsx, c0 dsy)
        f = coef[:, 0]
        order = [0, 3, 1, 2]
        scale_j = np.ones((n, 4))
        scale_j[:, 2:] = f[:, None]
        cov = minv[:, order][:, :, order] / (scale_j[:, :, None] * scale_j[:, None, :])
        if not weighted:
            cov = cov * (chi2 / dof)[:, None, None]
        converged = last_step < np.maximum(tol_px, 0.1 * np.nan_to_num(sigma))
        return ShiftFit(s[:, 0], s[:, 1], f, coef[:, 3], cov, chi2, converged, iterations)


def fit_shift(epsf: SampledEpsf, windows, col0, row0, sx0, sy0, **options) -> ShiftFit:
    """`ShiftFitter.fit` with a fitter built for this call (build one and keep it to fit many
    batches against the same table)."""
    return ShiftFitter(epsf).fit(windows, col0, row0, sx0, sy0, **options)
