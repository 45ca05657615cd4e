"""The batched shift fit (Cao et al. eq. 11): flux, background and star position of each window
by Gauss-Newton against one sampled ePSF. The model is one implementation,
`shift_model.WindowModel.fill`; the Gauss-Newton steps run batched, or for one window at a time
with its scalars in Python floats (same steps, stops and results to rounding, far fewer numpy
calls)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from station.analysis.epsf_resample import SampledEpsf
from station.analysis.shift_model import WindowModel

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
    batch fit's ridge (1e-12 of ``A[3, 3]`` on the diagonal), by `_cholesky4` in Python floats (a
    LAPACK call costs more for one 4 x 4; `np.linalg.inv` when ``A`` is not numerically positive
    definite). Returns ``c = A^-1 b`` (4 floats), ``(A^-1)[1, 1]``, ``(A^-1)[2, 2]`` and the
    upper triangle of ``A^-1`` as a callable (only the last step needs it)."""
    a00, a01, a02, a03, b0, _, a11, a12, a13, b1, _, _, a22, a23, b2, _, _, _, a33, b3 = normal[:20]
    r = a33 * 1e-12
    ridged = (a00 + r, a01, a02, a03, a11 + r, a12, a13, a22 + r, a23, a33 + r)
    try:
        low, (p0, p1, p2, p3) = _cholesky4(ridged, math.sqrt)
        definite = p0 > 0 and p1 > 0 and p2 > 0 and p3 > 0
    except (ValueError, ZeroDivisionError):  # a pivot <= 0 (math.sqrt raises, or 1 / 0)
        definite = False
    if not definite:
        inv = np.linalg.inv(np.array(normal).reshape(5, 5)[:4, :4] + r * _EYE4)
        upper = tuple(inv[i, j] for i, j in _UPPER)
        return inv.dot([b0, b1, b2, b3]).tolist(), upper[4], upper[7], lambda: upper
    l00, l10, l20, l30, l11, l21, l31, l22, l32, l33 = low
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


def _secant_cut(step: float, previous: float) -> float:
    """`ShiftFitter.fit_one`'s step on one axis, cut where it reverses the previous step by more
    than a sixteenth of its square (an oscillation): the secant's share of it."""
    back = abs(previous)
    if step * previous < -0.0625 * back * back:
        return step * back / (back + abs(step) + 1e-300)
    return step


def _one_window_covariance(inverse: tuple, c0: float, resid_var: float) -> list:
    """Covariance ``[4][4]`` over (flux, background, sx, sy) of one window from the inverse
    normal matrix's upper triangle over (c0, c1, c2, c3), c1 and c2 being c0 times the shifts,
    scaled by `resid_var` (x / 0 in IEEE arithmetic where the flux is 0, as in the batch)."""
    i00, i01, i02, i03, i11, i12, i13, i22, i23, i33 = inverse
    f = resid_var / c0 if c0 != 0.0 else resid_var * math.copysign(math.inf, c0)
    ff = f / c0 if c0 != 0.0 else resid_var * math.inf
    return [
        [i00 * resid_var, i03 * resid_var, i01 * f, i02 * f],
        [i03 * resid_var, i33 * resid_var, i13 * f, i23 * f],
        [i01 * f, i13 * f, i11 * ff, i12 * ff],
        [i02 * f, i23 * f, i12 * ff, i22 * ff],
    ]


class ShiftFitter:
    """The shift fit (eq. 11) against one sampled ePSF, batched or one window at a time, on the
    window model `WindowModel` (prepared once per table and window shape: build one fitter per
    table and reuse it; the model and its derivatives are those of `render`). One-window fits
    (`fit_one`) work in the model's kept one-window buffers: one fitter (and the centroider that
    holds it) must not fit single windows in several threads at once; build one per thread."""

    def __init__(self, epsf: SampledEpsf) -> None:
        self.model = WindowModel(epsf)
        self.epsf = epsf
        self.m = self.model.m
        self._origin_px = np.array([epsf.origin_x_px, epsf.origin_y_px])

    def fit_one(
        self, d, col0, row0, sx, sy, variance_fn=None, n_iter: int = 10, tol_px: float = 1e-4
    ) -> tuple:
        """`fit` of one window ``d [h, w]``, its scalar parts in Python floats: the same
        steps, stops and results as the batch (to rounding).

        Parameters
        ----------
        d : array [h, w]
            Pixel values (ADU).
        col0, row0 : float
            Sensor position (px) of the window's pixel [0, 0].
        sx, sy : float
            Starting star position (sensor px).
        variance_fn : callable or None
            ``variance_fn(model_adu) -> variance_adu2`` (as in `fit`); None: unweighted.
        n_iter : int
            Most Gauss-Newton steps.
        tol_px : float
            Convergence step (px).

        Returns
        -------
        tuple
            ``((sx, sy, flux, background, chi2, converged, iterations), cov)``: the first as
            floats (px, table units, ADU per pixel, chi-square, 1.0 / 0.0, count), ``cov`` the
            4 x 4 covariance over (flux, background, sx, sy) as lists (NaN or infinite where
            the flux is 0, as in the batch).
        """
        h, w = d.shape
        m = self.m
        # the window's pixels: the design's fifth column; g_w: its transpose over the variances
        window = self.model.one_window(h, w)
        window.data[0] = d.ravel()
        g_w = window.g_over_var[0]
        a0x = (col0 - self.epsf.origin_x_px) * m
        a0y = (row0 - self.epsf.origin_y_px) * m
        weighted = variance_fn is not None
        dof = max(h * w - 4, 1)
        var = None  # pixel variances of the weights; the first step is unweighted
        prev_x = prev_y = 0.0
        n_iter = max(n_iter, 1)
        for it in range(n_iter):
            g = self.model.fill(window, a0x - sx * m, a0y - sy * m)[0]  # [P, Px, Py, 1, d]
            g_t = g.T if var is None else np.divide(g.T, var, out=g_w)
            normal = g_t.dot(g).ravel().tolist()
            (c0, c1, c2, c3), i11, i22, inverse = _solve4(normal)
            rx, ry = _clipped_ratio(c1, c0), _clipped_ratio(c2, c0)
            if it:
                rx, ry = _secant_cut(rx, prev_x), _secant_cut(ry, prev_y)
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
        cov = _one_window_covariance(inverse(), c0, 1.0 if weighted else chi2 / dof)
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
        least squares that cannot oscillate when the table is inexact at high SNR. A star stops
        when its step is below ``tol_px / 100`` or `STOP_SIGMA` of its standard error, and is
        ``converged`` when its last step was below ``tol_px`` or 10 % of its standard error. Up
        to `SMALL_BATCH` windows are fitted one at a time (`fit_one`: same results to rounding,
        far fewer numpy calls).

        Parameters
        ----------
        windows : array [n, h, w]
            Pixel values (ADU).
        col0, row0 : arrays [n] or scalars
            Sensor position (px) of each window's pixel [0, 0].
        sx0, sy0 : arrays [n] or scalars
            Starting star positions (sensor px).
        variance_fn : callable or None
            ``variance_fn(model_adu) -> variance_adu2``; None: unweighted, the covariance
            scaled by the residual variance.
        n_iter : int
            Most Gauss-Newton steps.
        tol_px : float
            Convergence step (px).
        chunk : int
            Stars per vectorised chunk.

        Returns
        -------
        ShiftFit
            sx, sy (px), flux (table units), background (ADU per pixel), covariance
            [n, 4, 4] over (flux, background, sx, sy), chi2, converged, iterations.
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
        window = self.model.window_design(n, h, w)
        window.data[:] = data.reshape(n, h * w)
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
        s_k, a_k = s, a0
        w_k = None  # the first step is unweighted
        prev = np.zeros((n, 2))
        for it in range(max(n_iter, 1)):
            a_star = a_k - s_k * m
            g = self.model.fill(window, a_star[:, 0], a_star[:, 1])  # [P, Px, Py, 1, d]
            gwt = (g if w_k is None else g * w_k).transpose(0, 2, 1)
            normal = gwt @ g  # [n, 5, 5]: the normal matrix, then the right-hand side
            inv = _inverse4_batch(normal[:, :4, :4])  # a 1e-12 ridge: an empty window is finite
            c = inv @ normal[:, :4, 4:]  # [n, 4, 1]: (flux, flux dsx, flux dsy, background)
            d_k = g[:, :, 4:]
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
            model = g[:, :, :4] @ c  # the linearised model at the new shift, [n, h*w, 1]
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
                k, s_k, a_k = k[keep], s_k[keep], a_k[keep]
                step, model, c = step[keep], model[keep], c[keep]
                w_k = None if w_k is None else w_k[keep]
                remaining = window.head(len(k))  # its memory: the windows go first
                remaining.data[:] = window.data[keep]
                window = remaining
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
    batches against the same table).

    Parameters
    ----------
    epsf : SampledEpsf
        The table.
    windows, col0, row0, sx0, sy0, **options
        As `ShiftFitter.fit` takes them (windows [n, h, w] ADU, positions in sensor px).

    Returns
    -------
    ShiftFit
        Positions (px), flux, background (ADU), covariance [n, 4, 4], flags.
    """
    return ShiftFitter(epsf).fit(windows, col0, row0, sx0, sy0, **options)
