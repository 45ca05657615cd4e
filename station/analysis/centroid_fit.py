"""Model-fitting centroiders: pixel-integrated Gaussian, reference-ePSF resampling (Cao et al.)
and the pupil-model ePSF (``epsf_model``). Batch convention as in `station.analysis.centroid`."""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

from station.analysis.centroid import (
    Centroider,
    CentroidResult,
    NoiseModel,
    border_pixels,
)
from station.analysis.epsf import ReferenceEpsf
from station.analysis.epsf_model import PupilOptics, fit_pupil_model
from station.analysis.epsf_resample import solve_regularised
from station.analysis.shift_fit import ShiftFitter


def _initial_guess(data, col0, row0):
    """Border-median background and CoG of the positive remainder (px, sensor)."""
    n, h, w = data.shape
    if n == 1:
        x, y, level, signal, total = _initial_guess_one(data[0], float(col0[0]), float(row0[0]))
        return np.array([x]), np.array([y]), np.array([level]), signal[None], np.array([total])
    ring = np.sort(border_pixels(data), axis=1)
    k = ring.shape[1]
    level = 0.5 * (ring[:, (k - 1) // 2] + ring[:, k // 2])  # the median, exactly
    signal = np.maximum(data - level[:, None, None], 0.0)
    total = signal.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        x = col0 + signal.sum(axis=1) @ np.arange(w, dtype=float) / total
        y = row0 + signal.sum(axis=2) @ np.arange(h, dtype=float) / total
    bad = ~np.isfinite(x) | ~np.isfinite(y)
    if bad.any():
        x = np.where(bad, col0 + (w - 1) / 2, x)
        y = np.where(bad, row0 + (h - 1) / 2, y)
    return x, y, level, signal, total


_GUESS_CONSTANTS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _initial_guess_one(d, col0, row0):
    """`_initial_guess` of one window ``d [h, w]`` in Python floats (``signal`` an array)."""
    h, w = d.shape
    if (h, w) not in _GUESS_CONSTANTS:
        border = np.ones((h, w), bool)
        border[1:-1, 1:-1] = False
        r, c = np.mgrid[:h, :w]
        moments = np.stack([np.ones(h * w), c.ravel(), r.ravel()], axis=1).astype(float)
        _GUESS_CONSTANTS[h, w] = (np.flatnonzero(border), moments)
    ring_idx, moments = _GUESS_CONSTANTS[h, w]
    ring = d.take(ring_idx)
    ring.sort()
    k = len(ring)
    level = 0.5 * float(ring[(k - 1) // 2] + ring[k // 2])
    signal = np.maximum(d - level, 0.0)
    total, sum_x, sum_y = signal.ravel().dot(moments).tolist()
    x = y = math.nan
    if total > 0:
        x, y = col0 + sum_x / total, row0 + sum_y / total
    if not (math.isfinite(x) and math.isfinite(y)):
        x, y = col0 + (w - 1) / 2, row0 + (h - 1) / 2
    return x, y, level, signal, total


class ResamplingCentroider(Centroider):
    """Cao et al.: fit ``flux * ePSF(X - sx, Y - sy) + background`` (eq. 9, 11) with the sampled
    reference; centroid = reference centroid + fitted position (eq. 12). With a `NoiseModel`
    the fit is weighted by the model's Poisson + read-noise variance."""

    name = "resampling"

    def __init__(
        self, reference: ReferenceEpsf, noise: NoiseModel | None = None, n_iter: int = 20, **kw
    ) -> None:
        super().__init__(noise, **kw)
        self.reference = reference
        self.n_iter = int(n_iter)
        self._fitter = ShiftFitter(reference.sampled())

    def _variance_fn(self):
        """The noise model's variance function for the fit's weights, or None (unweighted)."""
        return None if self.noise is None else self.noise.variance_adu2

    def _measure(self, data, col0, row0):
        ref = self.reference
        x0, y0, _, _, _ = _initial_guess(data, col0, row0)
        fit = self._fitter.fit(
            data,
            col0,
            row0,
            x0 - ref.centroid_x_px,
            y0 - ref.centroid_y_px,
            variance_fn=self._variance_fn(),
            n_iter=self.n_iter,
        )
        x = fit.sx + ref.centroid_x_px
        y = fit.sy + ref.centroid_y_px
        ok = fit.converged & (fit.flux > 0)
        return CentroidResult(
            x,
            y,
            np.sqrt(fit.cov[:, 2, 2]),
            np.sqrt(fit.cov[:, 3, 3]),
            flux=fit.flux,
            background=fit.background,
            ok=ok,
        )

    def _measure_one(self, d, col0, row0):
        """`_measure` of one window ``d [h, w]`` in Python floats (`ShiftFitter.fit_one`)."""
        ref = self.reference
        x0, y0, _, _, _ = _initial_guess_one(d, col0, row0)
        (sx, sy, flux, bg, _, converged, _), cov = self._fitter.fit_one(
            d,
            col0,
            row0,
            x0 - ref.centroid_x_px,
            y0 - ref.centroid_y_px,
            self._variance_fn(),
            self.n_iter,
        )
        var_x, var_y = cov[2][2], cov[3][3]
        values = np.array(
            [
                sx + ref.centroid_x_px,
                sy + ref.centroid_y_px,
                math.sqrt(var_x) if var_x >= 0.0 else math.nan,
                math.sqrt(var_y) if var_y >= 0.0 else math.nan,
                flux,
                bg,
            ]
        )
        return CentroidResult(
            values[0:1],
            values[1:2],
            values[2:3],
            values[3:4],
            flux=values[4:5],
            background=values[5:6],
            ok=np.array([converged > 0 and flux > 0]),
        )


class EpsfModelCentroider(ResamplingCentroider):
    """Resampling fit against a finely tabulated pupil-phase + pixel-aperture ePSF model fitted to
    the measured reference grid (see `station.analysis.epsf_model`).

    Either pass ``optics`` (`PupilOptics`) and the model is fitted to ``reference`` here, or pass
    ``model`` (an already fitted `PupilModel`).
    """

    name = "epsf_model"

    def __init__(
        self,
        reference: ReferenceEpsf,
        noise: NoiseModel | None = None,
        optics: PupilOptics | None = None,
        model=None,
        oversampling: int = 16,
        n_iter: int = 20,
        **kw,
    ) -> None:
        if model is None:
            if optics is None:
                raise ValueError("epsf_model needs optics=PupilOptics(...) or model=...")
            model = fit_pupil_model(reference, optics)
        self.model = model
        fine = model.tabulate(reference, oversampling=oversampling)
        super().__init__(fine, noise=noise, n_iter=n_iter, **kw)


def _pixel_integrals(pix, centre, sigma):
    """Integral of a unit 1-D Gaussian over each pixel and its derivatives by centre and sigma."""
    s2 = np.sqrt(2.0) * sigma[:, None]
    hi = (pix + 0.5 - centre[:, None]) / s2
    lo = (pix - 0.5 - centre[:, None]) / s2
    e = 0.5 * (erf(hi) - erf(lo))
    g_hi = np.exp(-(hi**2)) / np.sqrt(np.pi)
    g_lo = np.exp(-(lo**2)) / np.sqrt(np.pi)
    de_dc = -(g_hi - g_lo) / s2
    de_ds = -(g_hi * hi - g_lo * lo) / sigma[:, None]
    return e, de_dc, de_ds


# A frame's free width counts as collapsed when it lies this many scaled MADs below the batch
# median (a spot narrower than the optics make it).
WIDTH_COLLAPSE_MADS = 5.0
_ALL_TERMS = (0, 1, 2, 3, 4, 5)
_FIXED_WIDTH_TERMS = (0, 1, 4, 5)


class GaussCentroider(Centroider):
    """Pixel-integrated 2-D Gaussian (axis-aligned, sigma_x, sigma_y) plus background, fitted by
    Levenberg-Marquardt over the batch; noise weighting with a `NoiseModel`.

    On an undersampled spot (width about 0.3 px) that straddles a pixel edge, the free width is
    not identified: the fit can collapse to a width near 0.1 px and move the centre by several
    hundredths of a pixel (docs/study.md, "Random error"). Such a frame (its width more than
    `WIDTH_COLLAPSE_MADS` scaled MADs below the batch median, in a batch of at least 8) is
    fitted again with the width fixed at the batch median; `CentroidResult.constrained` marks
    those frames. Chi-square does not arbitrate: the Gaussian is not the spot's true profile, and
    the collapsed fit of such a frame is often the lower one by more than its noise.
    """

    name = "gauss"

    def __init__(self, noise: NoiseModel | None = None, n_iter: int = 20, **kw) -> None:
        super().__init__(noise, **kw)
        self.n_iter = int(n_iter)

    def _model(self, theta, xs, ys):
        x, y, sgx, sgy, flux, bg = theta.T
        ex, ex_c, ex_s = _pixel_integrals(xs, x, sgx)
        ey, ey_c, ey_s = _pixel_integrals(ys, y, sgy)
        n = len(x)
        prof = ey[:, :, None] * ex[:, None, :]
        model = flux[:, None, None] * prof + bg[:, None, None]
        f = flux[:, None, None]
        jac = np.stack(
            [
                f * ey[:, :, None] * ex_c[:, None, :],
                f * ey_c[:, :, None] * ex[:, None, :],
                f * ey[:, :, None] * ex_s[:, None, :],
                f * ey_s[:, :, None] * ex[:, None, :],
                prof,
                np.ones_like(prof),
            ],
            axis=-1,
        )
        return model.reshape(n, -1), jac.reshape(n, -1, 6)

    def _measure(self, data, col0, row0):
        n, h, w = data.shape
        xs = col0[:, None] + np.arange(w)[None, :]
        ys = row0[:, None] + np.arange(h)[None, :]
        x0, y0, level, signal, total = _initial_guess(data, col0, row0)
        safe = np.where(total > 0, total, 1.0)
        mxx = np.einsum("nrc,nc->n", signal, (xs - x0[:, None]) ** 2) / safe
        myy = np.einsum("nrc,nr->n", signal, (ys - y0[:, None]) ** 2) / safe
        sg0 = np.sqrt(np.clip(0.5 * (mxx + myy) - 1 / 12, 0.09, 4.0))
        start = np.stack([x0, y0, sg0, sg0, total, level], axis=1)
        d = data.reshape(n, -1)
        theta, jac, wts, chi2 = self._fit(d, xs, ys, start, _ALL_TERMS)
        constrained = self._refit_collapsed_widths(d, xs, ys, start, theta, jac, wts, chi2)
        jw = jac * wts[:, :, None]
        cov = solve_regularised(np.matmul(jw.transpose(0, 2, 1), jac), None)
        if self.noise is None:
            cov = cov * (chi2 / max(h * w - 6, 1))[:, None, None]
        return CentroidResult(
            theta[:, 0],
            theta[:, 1],
            np.sqrt(cov[:, 0, 0]),
            np.sqrt(cov[:, 1, 1]),
            flux=theta[:, 4],
            background=theta[:, 5],
            ok=theta[:, 4] > 0,
            constrained=constrained,
        )

    def _fit(self, d, xs, ys, theta, terms):
        """Levenberg-Marquardt over the batch from `theta` ``[n, 6]``, moving only `terms`
        (indices into x, y, sigma_x, sigma_y, flux, background). Returns theta, the Jacobian of
        the moved terms ``[n, p, k]``, the weights ``[n, p]`` and chi-square ``[n]``."""
        free = slice(None) if len(terms) == 6 else list(terms)  # a slice: views, no copies
        var_fn = None if self.noise is None else self.noise.variance_adu2
        wts = np.ones_like(d) if var_fn is None else 1.0 / var_fn(d)
        lam = np.full(len(d), 1e-3)
        model, jac = self._model(theta, xs, ys)
        jac = jac[:, :, free]
        chi2 = np.sum(wts * (d - model) ** 2, 1)
        eye = np.eye(len(terms))
        for _ in range(self.n_iter):
            jw = jac * wts[:, :, None]
            hess = np.matmul(jw.transpose(0, 2, 1), jac)
            grad = np.einsum("npk,np->nk", jw, d - model)
            damp = hess + lam[:, None, None] * eye * np.diagonal(hess, 0, 1, 2)[:, :, None]
            trial = theta.copy()
            trial[:, free] += solve_regularised(damp, grad)
            trial[:, 2:4] = np.clip(trial[:, 2:4], 0.05, 10.0)
            m_t, j_t = self._model(trial, xs, ys)
            chi2_t = np.sum(wts * (d - m_t) ** 2, 1)
            better = chi2_t < chi2
            theta = np.where(better[:, None], trial, theta)
            model = np.where(better[:, None], m_t, model)
            jac = np.where(better[:, None, None], j_t[:, :, free], jac)
            chi2 = np.where(better, chi2_t, chi2)
            lam = np.where(better, lam * 0.3, lam * 10.0)
            if var_fn is not None:
                wts = 1.0 / var_fn(model)
                chi2 = np.sum(wts * (d - model) ** 2, 1)
        return theta, jac, wts, chi2

    def _refit_collapsed_widths(self, d, xs, ys, start, theta, jac, wts, chi2):
        """Fit the frames whose free width collapsed (see the class docstring) again with the
        batch-median width; `theta`, `jac`, `wts` and `chi2` are updated in place (the width's
        Jacobian columns zeroed: it is no longer fitted). Returns the mask of those frames
        ``[n]``."""
        constrained = np.zeros(len(d), bool)
        if len(d) < 8:
            return constrained
        widths = theta[:, 2:4]
        median = np.median(widths, axis=0)
        mad = 1.4826 * np.median(np.abs(widths - median), axis=0)
        collapsed = np.any(widths < median - WIDTH_COLLAPSE_MADS * mad, axis=1)
        if not collapsed.any():
            return constrained
        k = np.flatnonzero(collapsed)
        again = start[k].copy()
        again[:, 2:4] = median
        fixed, fixed_jac, fixed_wts, fixed_chi2 = self._fit(
            d[k], xs[k], ys[k], again, _FIXED_WIDTH_TERMS
        )
        theta[k] = fixed
        full_jac = np.zeros((len(k),) + jac.shape[1:])
        full_jac[:, :, list(_FIXED_WIDTH_TERMS)] = fixed_jac
        jac[k] = full_jac
        wts[k] = fixed_wts
        chi2[k] = fixed_chi2
        constrained[k] = True
        return constrained
