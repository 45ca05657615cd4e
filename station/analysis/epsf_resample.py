"""Separable windowed-sinc resampling of a sampled ePSF (Cao et al. eq. 9); the shift fit
(eq. 11) on it is `shift_fit`.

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

from dataclasses import dataclass

import numpy as np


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
    """The interpolation kernel and its derivative.

    Parameters
    ----------
    t_px : array, any shape
        Offsets from a sample (px).
    spacing_px : float
        Sample spacing of the table (px).
    half_width : float or None
        Lanczos half-width in samples; None: the plain sinc.

    Returns
    -------
    w, dw_dt : arrays, shape of `t_px`
        ``w(t)`` (unitless) and ``dw/dt`` (per px).
    """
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
    """Kernel matrix ``K[n, p, k] = w(pix[n, p] - star[n] - u_k)`` along one axis.

    Fast form (pixels one px apart, ``1 / spacing_px`` an integer): with ``x = t / h = a - j``
    (``a`` per star, ``j`` integer), ``sin(pi x) = (-1)^j sin(pi a)``, so one sine and cosine per
    star give the whole matrix; otherwise the kernel is evaluated at every offset.

    Parameters
    ----------
    pix_px : array [n, p]
        Sensor coordinates (px) of each window's pixel centres along the axis.
    star_px : array [n]
        Star reference positions (px).
    origin_px, spacing_px : float
        The table's first sample and sample spacing along the axis (px).
    n_samples : int
        Table samples along the axis.
    half_width : float or None
        Lanczos half-width in samples; None: the plain sinc.

    Returns
    -------
    K, dK_dstar : arrays [n, p, n_samples]
        The kernel (unitless) and its derivative by the star position (per px); may be
        read-only strided views.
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
    """Unit-flux model of stars in windows, and its derivatives by the star position.

    Parameters
    ----------
    epsf : SampledEpsf
        The table.
    x_pix : array [n, cols]
        Sensor x (px) of each window's pixel centres.
    y_pix : array [n, rows]
        Sensor y (px) of each window's pixel centres.
    sx, sy : arrays [n]
        Star reference positions (sensor px).
    derivatives : bool
        Also return ``dP/dsx`` and ``dP/dsy``.

    Returns
    -------
    P, dP_dsx, dP_dsy : arrays [n, rows, cols]
        The model (table units per unit flux) and its derivatives (per px); None for the
        derivatives when `derivatives` is False.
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
    """Batched ``hess^-1 grad`` with a 1e-12 relative ridge, so that an empty window (singular
    normal matrix) gives a finite, flagged result.

    Parameters
    ----------
    hess : array [n, k, k]
        Normal matrices.
    grad : array [n, k] or None
        Right-hand sides; None returns the inverses.

    Returns
    -------
    array [n, k] or [n, k, k]
        The solutions, or the (ridged) inverses when `grad` is None.
    """
    k = hess.shape[-1]
    scale = np.trace(hess, axis1=1, axis2=2) / k
    ridge = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0) * 1e-12
    h = np.nan_to_num(hess) + ridge[:, None, None] * np.eye(k)
    if grad is None:
        return np.linalg.inv(h)
    return np.linalg.solve(h, np.nan_to_num(grad)[:, :, None])[:, :, 0]
