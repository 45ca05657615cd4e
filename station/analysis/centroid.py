"""Star centroiding: the common batch interface and the centre-of-gravity family.

Batch convention: ``windows [n, h, w]`` in ADU (not necessarily background-free), ``col0, row0
[n]`` the sensor position of window pixel ``[0, 0]`` (window pixel ``[r, c]`` is sensor pixel
``x = col0 + c, y = row0 + r``; pixel centres at integers). Results are sensor coordinates in px.

Algorithms: ``cog``, ``cog_threshold``, ``cog_sine`` (here), ``gauss``, ``resampling`` and
``epsf_model`` (`station.analysis.centroid_fit`), registered once in
`station.analysis.centroiders`. Build one with `make_centroider` there; call it as
``centroider(windows, col0, row0)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from station.analysis.linear_solve import solve_least_squares
from station.errors import AnalysisError, SaturatedFrame, StarNotFound


@dataclass(frozen=True)
class NoiseModel:
    """Pixel noise in ADU: variance = read_noise_adu**2 + max(value - bias_adu, 0) / gain."""

    read_noise_adu: float
    gain_e_per_adu: float
    bias_adu: float = 0.0

    def variance_adu2(self, value_adu: np.ndarray) -> np.ndarray:
        """Variance (ADU^2) of pixels whose expected value is ``value_adu`` (ADU, bias included);
        a fresh array (the fits call this once per reweighting step, on 25 pixels).

        Parameters
        ----------
        value_adu : array, any shape
            Expected pixel values (ADU, bias included).

        Returns
        -------
        array, same shape
            ``read_noise_adu**2 + max(value - bias_adu, 0) / gain_e_per_adu`` (ADU^2).
        """
        value = np.asarray(value_adu, float)
        signal = np.maximum(value - self.bias_adu if self.bias_adu else value, 0.0)
        signal /= self.gain_e_per_adu
        signal += self.read_noise_adu**2
        return signal


@dataclass
class CentroidResult:
    """Centroids in sensor px with standard errors (NaN where not known) and a validity mask."""

    x_px: np.ndarray
    y_px: np.ndarray
    sigma_x_px: np.ndarray
    sigma_y_px: np.ndarray
    flux: np.ndarray | None = None  # ADU summed over the star
    background: np.ndarray | None = None  # ADU per pixel
    ok: np.ndarray | None = None
    constrained: np.ndarray | None = None  # True where a fit fixed a term the frame could not
    # identify (gauss: its width, `GaussCentroider`); None: the algorithm never does


class Centroider:
    """Base class: validates the batch, flags bad windows; subclasses implement `_measure`."""

    name = "base"

    def __init__(self, noise: NoiseModel | None = None, edge_margin_px: float = 1.0) -> None:
        self.noise = noise
        self.edge_margin_px = float(edge_margin_px)

    def __call__(
        self,
        windows: np.ndarray,
        col0: np.ndarray | float,
        row0: np.ndarray | float,
        *,
        saturation_adu: float | None = None,
        strict: bool = False,
    ) -> CentroidResult:
        """Centroid every window. Bad windows get ``ok = False``; with ``strict`` they raise
        `StarNotFound` (empty window, star at the edge) or `SaturatedFrame`."""
        data = np.asarray(windows, dtype=float)
        if data.ndim == 2:
            data = data[None]
        if data.ndim != 3 or min(data.shape[1:]) < 3:
            raise AnalysisError(f"windows must be [n, h, w] with h, w >= 3, got {data.shape}.")
        n, h, w = data.shape
        m = self.edge_margin_px
        if n == 1 and saturation_adu is None and not strict:
            # one window, no saturation check: `_measure_one`, and the same flags in Python
            # floats (a sorted window gives max and median at once)
            c, r = _offset_one(col0), _offset_one(row0)
            result = self._measure_one(data[0], c, r)
            s = data.flatten()
            s.sort()
            k = len(s)
            peak, med = float(s[-1]), 0.5 * float(s[(k - 1) // 2] + s[k // 2])
            x, y = float(result.x_px[0]), float(result.y_px[0])
            good = peak - med > 0 and math.isfinite(x) and math.isfinite(y)
            good = good and c + m <= x <= c + w - 1 - m and r + m <= y <= r + h - 1 - m
            result.ok = np.array([good and (result.ok is None or bool(result.ok[0]))])
            return result
        c0 = _offsets(col0, n)
        r0 = _offsets(row0, n)
        result = self._measure(data, c0, r0)
        ok = np.ones(n, bool) if result.ok is None else result.ok.copy()
        span = data.max(axis=(1, 2)) - np.median(data, axis=(1, 2))
        empty = ~(span > 0) | ~np.isfinite(result.x_px) | ~np.isfinite(result.y_px)
        edge = (
            (result.x_px < c0 + m)
            | (result.x_px > c0 + w - 1 - m)
            | (result.y_px < r0 + m)
            | (result.y_px > r0 + h - 1 - m)
        )
        saturated = np.zeros(n, bool)
        if saturation_adu is not None:
            saturated = np.any(data >= saturation_adu, axis=(1, 2))
        ok &= ~(empty | edge | saturated)
        result.ok = ok
        if strict and not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            if saturated[k]:
                raise SaturatedFrame(
                    f"window {k} has pixels at or above {saturation_adu} ADU; shorten the "
                    "exposure or dim the collimator."
                )
            where = "holds no star" if empty[k] else "has its star at the window edge"
            raise StarNotFound(
                f"window {k} {where} (x={result.x_px[k]:.2f}, y={result.y_px[k]:.2f} px); "
                "re-centre the region of interest on the star."
            )
        return result

    def _measure(self, data: np.ndarray, col0: np.ndarray, row0: np.ndarray) -> CentroidResult:
        raise NotImplementedError

    def _measure_one(self, d: np.ndarray, col0: float, row0: float) -> CentroidResult:
        """`_measure` of one window ``d [h, w]`` at ``(col0, row0)`` px; algorithms with a faster
        one-window path override it."""
        return self._measure(d[None], np.array([col0]), np.array([row0]))


def _offset_one(value: np.ndarray | float) -> float:
    """The window offset (px) of a one-window call as a float."""
    if isinstance(value, (int, float)):
        return float(value)
    return float(_offsets(value, 1)[0])


def _offsets(value: np.ndarray | float, n: int) -> np.ndarray:
    """A window offset (px) as a float array [n], a fresh copy."""
    if isinstance(value, (int, float)):
        return np.array([float(value)] * n)
    return np.broadcast_to(np.asarray(value, float), (n,)).copy()


def weighted_cog(
    weights: np.ndarray, col0: np.ndarray, row0: np.ndarray, var_adu2: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CoG of ``weights [n, h, w]``: ``x, y, sigma_x, sigma_y, sum``; sigmas from ``var_adu2``.

    Parameters
    ----------
    weights : array [n, h, w]
        Non-negative weights per window pixel (ADU, background removed and thresholded).
    col0, row0 : array [n]
        Sensor position (px) of window pixel ``[0, 0]`` (pixel centres at integers).
    var_adu2 : array [n, h, w] or None
        Variance of each weight (ADU^2); None: no sigmas.

    Returns
    -------
    x, y : array [n]
        Centroids in sensor px; nan for a window whose weights sum to 0.
    sigma_x, sigma_y : array [n]
        Their standard errors (px) propagated from `var_adu2`; nan without it.
    total : array [n]
        Sum of the weights (ADU).
    """
    n, h, w = weights.shape
    xs = col0[:, None] + np.arange(w)[None, :]
    ys = row0[:, None] + np.arange(h)[None, :]
    total = weights.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        x = np.einsum("nrc,nc->n", weights, xs) / total
        y = np.einsum("nrc,nr->n", weights, ys) / total
        if var_adu2 is None:
            sx = sy = np.full(n, np.nan)
        else:
            sx = np.sqrt(np.einsum("nrc,nc->n", var_adu2, (xs - x[:, None]) ** 2)) / np.abs(total)
            sy = np.sqrt(np.einsum("nrc,nr->n", var_adu2, (ys - y[:, None]) ** 2)) / np.abs(total)
    return x, y, sx, sy, total


class CogCentroider(Centroider):
    """Plain centre of gravity of the raw window (no background removal)."""

    name = "cog"

    def _measure(self, data, col0, row0):
        var = None if self.noise is None else self.noise.variance_adu2(data)
        x, y, sx, sy, total = weighted_cog(data, col0, row0, var)
        return CentroidResult(x, y, sx, sy, flux=total, background=np.zeros(len(x)))


def border_pixels(data: np.ndarray) -> np.ndarray:
    """The outer ring of each window, ``[n, 2 (h + w) - 4]``.

    Parameters
    ----------
    data : array [n, h, w]
        Windows (ADU), h, w >= 2.

    Returns
    -------
    array [n, 2 (h + w) - 4]
        The border pixels of each window: top row, bottom row, then left and right columns.
    """
    return np.concatenate(
        [data[:, 0, :], data[:, -1, :], data[:, 1:-1, 0], data[:, 1:-1, -1]], axis=1
    )


def estimate_background(data: np.ndarray, method: str = "border") -> tuple[np.ndarray, np.ndarray]:
    """Per-window background level and pixel noise (ADU): border median and 1.4826 MAD, or a
    3-sigma-clipped median/MAD of the whole window (``method="sigma_clip"``).

    Parameters
    ----------
    data : array [n, h, w]
        Windows (ADU).
    method : str
        ``"border"`` or ``"sigma_clip"`` (5 iterations of 3-sigma clipping).

    Returns
    -------
    level : array [n]
        Background level per window (ADU).
    noise : array [n]
        Pixel noise per window (ADU, 1.4826 MAD; 0 for a flat border).

    Raises
    ------
    AnalysisError
        An unknown `method`.
    """
    if method == "border":
        ring = border_pixels(data)
        level = np.median(ring, axis=1)
        noise = 1.4826 * np.median(np.abs(ring - level[:, None]), axis=1)
        return level, noise
    if method != "sigma_clip":
        raise AnalysisError(f"background method {method!r}: use 'border' or 'sigma_clip'.")
    flat = data.reshape(len(data), -1)
    keep = np.ones_like(flat, bool)
    for _ in range(5):
        masked = np.where(keep, flat, np.nan)
        level = np.nanmedian(masked, axis=1)
        noise = 1.4826 * np.nanmedian(np.abs(masked - level[:, None]), axis=1)
        keep = np.abs(flat - level[:, None]) <= 3.0 * np.maximum(noise, 1e-12)[:, None]
    return level, noise


class CogThresholdCentroider(Centroider):
    """CoG of ``value - background`` over the pixels above ``background + k * noise``.

    Pixel noise comes from the `NoiseModel` if given, else from the border's MAD.
    """

    name = "cog_threshold"

    def __init__(
        self, noise=None, background: str = "border", threshold_sigma: float = 3.0, **kw
    ) -> None:
        super().__init__(noise, **kw)
        self.background_method = background
        self.threshold_sigma = float(threshold_sigma)

    def _measure(self, data, col0, row0):
        level, mad = estimate_background(data, self.background_method)
        if self.noise is not None:
            pix_sigma = np.sqrt(self.noise.variance_adu2(level))
        else:
            pix_sigma = mad
        signal = data - level[:, None, None]
        above = signal > (self.threshold_sigma * pix_sigma)[:, None, None]
        weights = np.where(above, signal, 0.0)
        var = None
        if self.noise is not None:
            var = np.where(above, self.noise.variance_adu2(data), 0.0)
        elif np.all(mad > 0):
            var = np.where(above, mad[:, None, None] ** 2 + 0.0 * data, 0.0)
        x, y, sx, sy, total = weighted_cog(weights, col0, row0, var)
        return CentroidResult(x, y, sx, sy, flux=total, background=level)


@dataclass(frozen=True)
class SineCompensation:
    """S-curve model ``measured - true = sum_k a_k sin(2 pi k t) + b_k cos(2 pi k t)``, ``t`` the
    true position's fraction of a pixel (px)."""

    a: tuple[float, ...]
    b: tuple[float, ...]

    def bias_px(self, frac: np.ndarray) -> np.ndarray:
        """The modelled S-curve bias ``measured - true`` (px) at true pixel fractions `frac`.

        Parameters
        ----------
        frac : array, any shape
            True positions (px); only their fraction of a pixel matters (period 1 px).

        Returns
        -------
        array, same shape
            ``sum_k a_k sin(2 pi k t) + b_k cos(2 pi k t)`` (px).
        """
        t = np.asarray(frac, float)
        out = np.zeros_like(t)
        for k, (ak, bk) in enumerate(zip(self.a, self.b, strict=True), start=1):
            out += ak * np.sin(2 * np.pi * k * t) + bk * np.cos(2 * np.pi * k * t)
        return out

    def correct(self, measured_px: np.ndarray, n_iter: int = 8) -> np.ndarray:
        """Invert ``measured = true + bias(true)`` by fixed-point iteration (px).

        Parameters
        ----------
        measured_px : array, any shape
            Measured positions (px, one coordinate).
        n_iter : int
            Fixed-point iterations (converges where the bias slope is below 1).

        Returns
        -------
        array, same shape
            The compensated positions (px).
        """
        m = np.asarray(measured_px, float)
        x = m.copy()
        for _ in range(n_iter):
            x = m - self.bias_px(x)
        return x


def fit_sine_compensation(
    true_frac: np.ndarray, measured_frac: np.ndarray, harmonics: int = 1
) -> SineCompensation:
    """Least-squares sine model of the S-curve from true and measured positions (px; only the
    fraction of a pixel matters, differences are wrapped to [-0.5, 0.5)).

    Parameters
    ----------
    true_frac, measured_frac : array, any shape (same size)
        True and measured positions (px, one coordinate).
    harmonics : int
        Number of harmonics k = 1..harmonics (2 coefficients each).

    Returns
    -------
    SineCompensation
        The coefficients ``a_k``, ``b_k`` (px).

    Raises
    ------
    AnalysisError
        Fewer points than ``2 harmonics + 1``, or phases that do not determine the harmonics.
    """
    t = np.asarray(true_frac, float).ravel()
    err = (np.asarray(measured_frac, float).ravel() - t + 0.5) % 1.0 - 0.5
    cols = []
    for k in range(1, harmonics + 1):
        cols += [np.sin(2 * np.pi * k * t), np.cos(2 * np.pi * k * t)]
    design = np.stack(cols, axis=1)
    if len(t) < design.shape[1] + 1:
        raise AnalysisError(
            f"{len(t)} S-curve points cannot fit {harmonics} harmonic(s); measure more positions."
        )
    coef = solve_least_squares(
        design,
        err,
        f"the {harmonics}-harmonic sine S-curve compensation",
        "measure more distinct sub-pixel positions (at least 2k + 1 phases for harmonic k)",
        [f"{t}{k}" for k in range(1, harmonics + 1) for t in ("sin", "cos")],
    ).coef
    return SineCompensation(tuple(coef[0::2].tolist()), tuple(coef[1::2].tolist()))


class CogSineCentroider(CogThresholdCentroider):
    """Thresholded CoG corrected by a fitted sine S-curve per axis (the paper's baseline)."""

    name = "cog_sine"

    def __init__(
        self,
        noise=None,
        compensation_x: SineCompensation | None = None,
        compensation_y: SineCompensation | None = None,
        **kw,
    ) -> None:
        super().__init__(noise, **kw)
        if compensation_x is None:
            raise AnalysisError(
                "cog_sine needs compensation_x (and compensation_y): fit them with "
                "fit_sine_compensation from a measured S-curve."
            )
        self.comp_x = compensation_x
        self.comp_y = compensation_y if compensation_y is not None else compensation_x

    def _measure(self, data, col0, row0):
        res = super()._measure(data, col0, row0)
        res.x_px = self.comp_x.correct(res.x_px)
        res.y_px = self.comp_y.correct(res.y_px)
        return res
