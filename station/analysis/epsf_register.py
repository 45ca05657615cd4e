"""Model-free registration of the M x M reference grid images (no parametric PSF).

Each image's actual spot offset is measured against the grid's own interpolant with that image
left out: its sub-lattice of the interleaved table (`station.analysis.epsf`) is replaced by a
prediction from the neighbouring samples (4-point Lagrange stencil at +-1, +-2 samples of
``1 / M`` px along x and along y, averaged; a 2-point stencil for M = 2), and the image is fitted
(shift, flux, background free; `shift_fit.fit_shift`) against that table. To first order the
fit returns ``r = e - W (e - e_est)``, with ``e`` the true offset errors (actual minus commanded),
``e_est`` the errors the table was built with and ``W`` the stencil's coupling of each image to
its neighbours; the errors are solved from ``(I - W) e = r - W e_est`` by weighted least squares
with a Gaussian prior ``e ~ N(0, prior_sigma_px**2)`` (the stage's stated accuracy, or a width
estimated from the data when it is not stated), their mean set to zero (a common shift is not
observable), and the cycle repeated. The relative fluxes are given (a lamp monitor) or 1 (a
steady lamp), not fitted: the left-out fits' fluxes are biased wherever the stencil cannot
predict an image's peak (a sharp ePSF on a coarse grid), by several per cent on Cao et al.'s
bench, and a flux error spoils the table more than an offset error of the same size.

Offsets in px on the detector, same frame and sign as the commanded ones; uncertainties are
1 sigma from the fit covariance (scaled by the fit's residual, so that what the stencil cannot
predict counts as noise) combined with a stated prior (an estimated one narrows nothing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.analysis.epsf import GridOffsets, _grid_indices, build_reference_epsf
from station.analysis.epsf_resample import SampledEpsf
from station.analysis.linear_solve import normal_inverse, require_small
from station.analysis.shift_fit import fit_shift
from station.errors import AnalysisError

WIDE_PRIOR_PX = 0.1  # largest prior sigma estimated when the stage accuracy is not stated


@dataclass
class RegisteredOffsets:
    """Model-free estimate: the offsets (px; relative fluxes as given), their 1-sigma uncertainties
    (px), the prior used (px; `prior_stated` False: estimated from the data) and the RMS residual
    of the images against their left-out predictions (ADU per pixel)."""

    offsets: GridOffsets
    sigma_x_px: np.ndarray
    sigma_y_px: np.ndarray
    prior_sigma_px: float
    prior_stated: bool
    rms_residual_adu: float
    stencil_order: int
    truncation_rms_px: float | None  # RMS change of the offsets with the next lower stencil


STENCILS = {  # weights of the samples at +-s (in 1/M px) predicting the one left out
    2: {1: 0.5, -1: 0.5},
    4: {1: 2 / 3, -1: 2 / 3, 2: -1 / 6, -2: -1 / 6},
    6: {1: 3 / 4, -1: 3 / 4, 2: -3 / 10, -2: -3 / 10, 3: 1 / 20, -3: 1 / 20},
}


def stencil_order(m: int) -> int:
    """Highest stencil order whose samples all belong to other images (+-s not 0 mod M).

    Parameters
    ----------
    m : int
        Grid images per axis (M), at least 2.

    Returns
    -------
    int
        The stencil order (2, 4 or 6) of `STENCILS` used to predict a left-out image.
    """
    return max(order for order in STENCILS if order // 2 < m)


def _prediction(table: np.ndarray, order: int) -> np.ndarray:
    """Every table sample predicted from its neighbours along x and y (not from itself); the
    table is extended past its edges by point reflection (linear continuation)."""
    weights = STENCILS[order]
    pad = max(abs(s) for s in weights)
    padded = np.pad(table, pad, mode="reflect", reflect_type="odd")
    rows, cols = table.shape
    pred_x = sum(w * padded[pad:-pad, pad + s : pad + s + cols] for s, w in weights.items())
    pred_y = sum(w * padded[pad + s : pad + s + rows, pad:-pad] for s, w in weights.items())
    return 0.5 * (pred_x + pred_y)


def _coupling(ix: np.ndarray, iy: np.ndarray, m: int, order: int) -> np.ndarray:
    """``W[k, k']``: weight of image k' in the prediction of image k (rows sum to 1). Table
    column ``c + s`` holds the grid step ``ix - s`` (mod M), as `epsf.interleave` orders it."""
    k_img = len(ix)
    index = {(int(a), int(b)): n for n, (a, b) in enumerate(zip(ix, iy, strict=True))}
    w = np.zeros((k_img, k_img))
    for k in range(k_img):
        for s, weight in STENCILS[order].items():
            w[k, index[((ix[k] - s) % m, int(iy[k]))]] += 0.5 * weight
            w[k, index[(int(ix[k]), (iy[k] - s) % m)]] += 0.5 * weight
    return w


def _solve(a, b, sigma):
    """Weighted least squares of ``a e = b`` with ``sum(e) = 0``: estimate and variances."""
    k_img = len(b)
    # orthonormal basis of the zero-mean subspace (a's null space is the common shift)
    q = np.linalg.qr(np.eye(k_img) - 1.0 / k_img)[0][:, : k_img - 1]
    aq = (a / sigma[:, None]) @ q
    cov_z = normal_inverse(
        aq,
        "the model-free registration of the grid offsets",
        "the grid's images do not determine their offsets: acquire the whole M x M grid",
    )
    return q @ (cov_z @ (aq.T @ (b / sigma))), np.diag(q @ cov_z @ q.T)


def _measure(imgs, dx, dy, ix, iy, m, sx, sy, current: GridOffsets, orders):
    """Offset errors (x, y) [K] and their variances measured with each stencil order against
    the table built at `current`, and the RMS fit residual (ADU per pixel)."""
    k_img, h, w = imgs.shape
    ref = build_reference_epsf(imgs, dx, dy, sx, sy, actual=current)
    e_cur = np.stack([current.dx_px - dx, current.dy_px - dy], axis=1)
    col0, row0 = np.full(1, -sx), np.full(1, -sy)
    out = []
    for order in orders:
        coupling = _coupling(ix, iy, m, order)
        predicted = _prediction(ref.samples, order)
        r, var, chi2 = np.empty((k_img, 2)), np.empty((k_img, 2)), 0.0
        for k in range(k_img):
            left_out = ref.samples.copy()
            sl = (slice(m - 1 - iy[k], None, m), slice(m - 1 - ix[k], None, m))
            left_out[sl] = predicted[sl]
            epsf = SampledEpsf(left_out, ref.origin_x_px, ref.origin_y_px, ref.spacing_px)
            fit = fit_shift(
                epsf,
                imgs[k : k + 1],
                col0,
                row0,
                current.dx_px[k : k + 1],
                current.dy_px[k : k + 1],
            )
            r[k] = fit.sx[0] - dx[k], fit.sy[0] - dy[k]
            var[k] = np.maximum(np.diag(fit.cov[0])[2:], 1e-30)
            chi2 += fit.chi2[0]
        a = np.eye(k_img) - coupling
        solved = [_solve(a, r[:, i] - coupling @ e_cur[:, i], np.sqrt(var[:, i])) for i in (0, 1)]
        out.append(
            (
                np.stack([e for e, _ in solved], axis=1),
                np.stack([v for _, v in solved], axis=1),
                float(np.sqrt(chi2 / (k_img * h * w))),
            )
        )
    return out


def register_grid_offsets(
    images: np.ndarray,
    dx_px: np.ndarray,
    dy_px: np.ndarray,
    prior_sigma_px: float | None,
    star_x: float | None = None,
    star_y: float | None = None,
    n_iter: int = 3,
    relative_flux: np.ndarray | None = None,
) -> RegisteredOffsets:
    """Actual offsets and uncertainties of the grid images (module docstring); the stencil's
    truncation error (RMS change with the next lower order) joins each offset's standard error.

    Parameters
    ----------
    images, dx_px, dy_px : array [M*M, h, w], array [M*M], array [M*M]
        Grid images (ADU, averaged, dark-subtracted); commanded offsets (px on the detector).
    prior_sigma_px : float or None
        Stage accuracy (px, 1 sigma); None or <= 0: estimated from the data (empirical Bayes:
        the RMS of the errors beyond their uncertainties, at most `WIDE_PRIOR_PX`).
    star_x, star_y, n_iter : float or None, float or None, int
        Star position in the window (px; None: the window centre); registration passes.
    relative_flux : array [M*M] or None
        Source fluxes measured apart from the images (a lamp monitor; scaled to mean 1); None: 1.

    Returns
    -------
    RegisteredOffsets
        Offsets (px, mean error 0), 1-sigma uncertainties (px), the prior, the RMS residual (ADU
        per pixel), the stencil order and the truncation RMS (px; None for M < 3)."""
    imgs = np.asarray(images, float)
    if imgs.ndim != 3:
        raise AnalysisError(f"images must be [M*M, h, w], got shape {imgs.shape}.")
    k_img, h, w = imgs.shape
    dx = np.asarray(dx_px, float)
    dy = np.asarray(dy_px, float)
    m, ix, _ = _grid_indices(dx, "x")
    _, iy, _ = _grid_indices(dy, "y")
    if m < 2:
        raise AnalysisError(
            f"the grid has {k_img} image(s) at {m} offset(s) per axis: a reference needs an "
            "M x M grid with M >= 2 (steps_per_pixel); acquire the whole grid"
        )
    stated = prior_sigma_px is not None and prior_sigma_px > 0
    prior = float(prior_sigma_px) if stated else None
    sx = (w - 1) / 2.0 if star_x is None else float(star_x)
    sy = (h - 1) / 2.0 if star_y is None else float(star_y)
    order = stencil_order(m)
    orders = (order, order - 2) if order > 2 else (order,)
    rel = np.ones(k_img) if relative_flux is None else np.asarray(relative_flux, float)
    rel = rel / rel.mean()
    current = GridOffsets(dx.copy(), dy.copy(), rel, "commanded")
    for _ in range(n_iter):
        measured = _measure(imgs, dx, dy, ix, iy, m, sx, sy, current, orders)
        e, var, rms = measured[0]
        truncation = None
        if len(measured) > 1:
            truncation = float(np.sqrt(np.mean((e - measured[1][0]) ** 2)))
            var = var + truncation**2
        if not stated and prior is None:
            # empirical Bayes: the spread of the measured errors beyond their uncertainties
            prior = float(np.sqrt(np.clip(np.mean(e**2) - np.mean(var), 1e-16, WIDE_PRIOR_PX**2)))
        shrink = prior**2 / (prior**2 + var)
        e_post = e * shrink
        e_post -= e_post.mean(axis=0)
        # an estimated prior earns no credit: the measurement's own variance is reported
        var_post = var * shrink if stated else var
        current = GridOffsets(dx + e_post[:, 0], dy + e_post[:, 1], rel, "model-free")
    require_small(
        "the model-free registration's offset error (estimated minus commanded)",
        e_post,
        what="the grid images do not register against each other: check the reference grid",
    )
    offsets = GridOffsets(
        current.dx_px, current.dy_px, rel, "model-free registration (left-out interpolant)"
    )
    sigma = np.sqrt(var_post)
    return RegisteredOffsets(
        offsets, sigma[:, 0], sigma[:, 1], prior, stated, rms, order, truncation
    )
