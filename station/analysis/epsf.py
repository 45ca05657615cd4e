"""Reference ePSF from an M x M grid of sub-pixel-shifted star images (Cao et al. eq. 4, 10).

Coordinates. Window pixel ``[r, c]`` has window coordinates ``(x = c, y = r)`` (pixel centres at
integers). The *reference star position* is where the spot sits at zero commanded displacement,
given in window coordinates (default: the window centre). A spot displaced by ``+d`` px samples the
ePSF at ``(pixel centre - reference star position - d)``. The interleaved table holds
``samples[l, k] = f(u_k, v_l)`` with ``u_k = origin_x_px + k * spacing_px`` (same for ``v``), in px
relative to the reference star position; ``spacing_px = 1 / M``. For a 7 px window, the star at
its centre and offsets ``-0.5, -0.25, 0, +0.25`` px: 28 x 28 samples, origin ``-3.25`` px, last
sample ``+3.5`` px.

Normalisation: ``samples`` sum to ``M**2`` (so the ePSF integrates to 1 and a star of window flux
``F`` gives pixel values ``F * f``); ``flux_adu`` is the mean window flux of the input images.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.analysis.epsf_resample import SampledEpsf
from station.errors import AnalysisError


@dataclass
class GridOffsets:
    """Per-image actual spot offsets (px, same frame as the commanded ones) and relative flux
    (mean 1) of the M x M grid images, with how they were obtained."""

    dx_px: np.ndarray
    dy_px: np.ndarray
    relative_flux: np.ndarray
    method: str = ""
    images_at_nominal: np.ndarray | None = None  # [M*M, h, w] moved by a model, if one was used


@dataclass
class ReferenceEpsf:
    """Oversampled reference ePSF (see module docstring for the coordinates)."""

    samples: np.ndarray  # float [M * h, M * w], sums to M**2
    oversampling: int
    origin_x_px: float
    origin_y_px: float
    centroid_x_px: float  # eq. 10: plain CoG of the samples, px relative to the reference position
    centroid_y_px: float
    flux_adu: float
    provenance: dict[str, Any] = field(default_factory=dict)
    half_width: float | None = None  # interpolation kernel (Lanczos half-width in samples)

    @property
    def spacing_px(self) -> float:
        return 1.0 / self.oversampling

    def sampled(self) -> SampledEpsf:
        """The table in the form the resampling kernels use.

        Returns
        -------
        SampledEpsf
            The samples [M h, M w], their origin (px), spacing ``1 / M`` (px) and kernel half-width.
        """
        return SampledEpsf(
            self.samples, self.origin_x_px, self.origin_y_px, self.spacing_px, self.half_width
        )

    def grid_px(self) -> tuple[np.ndarray, np.ndarray]:
        """Sample positions ``u [cols]``, ``v [rows]`` in px relative to the reference position.

        Returns
        -------
        u : array [M w]
            Sample x positions (px) relative to the reference position.
        v : array [M h]
            Sample y positions (px).
        """
        rows, cols = self.samples.shape
        return (
            self.origin_x_px + self.spacing_px * np.arange(cols),
            self.origin_y_px + self.spacing_px * np.arange(rows),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain arrays and numbers, for a run file.

        Returns
        -------
        dict
            ``samples`` (array [M h, M w]), ``oversampling``, ``origin_x_px``,
            ``origin_y_px``, ``centroid_x_px``, ``centroid_y_px`` (px), ``flux_adu`` (ADU),
            ``half_width`` (samples, or None) and ``provenance``.
        """
        return {
            "samples": np.asarray(self.samples, dtype=float),
            "oversampling": int(self.oversampling),
            "origin_x_px": float(self.origin_x_px),
            "origin_y_px": float(self.origin_y_px),
            "centroid_x_px": float(self.centroid_x_px),
            "centroid_y_px": float(self.centroid_y_px),
            "flux_adu": float(self.flux_adu),
            "half_width": None if self.half_width is None else float(self.half_width),
            "provenance": dict(self.provenance),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReferenceEpsf:
        """The reference ePSF a run file stored (`to_dict`).

        Parameters
        ----------
        d : dict
            The `to_dict` fields (``half_width`` and ``provenance`` may be absent).

        Returns
        -------
        ReferenceEpsf
            The reference.
        """
        hw = d.get("half_width")
        return cls(
            samples=np.asarray(d["samples"], dtype=float),
            oversampling=int(d["oversampling"]),
            origin_x_px=float(d["origin_x_px"]),
            origin_y_px=float(d["origin_y_px"]),
            centroid_x_px=float(d["centroid_x_px"]),
            centroid_y_px=float(d["centroid_y_px"]),
            flux_adu=float(d["flux_adu"]),
            provenance=dict(d.get("provenance", {})),
            half_width=None if hw is None else float(hw),
        )


def _grid_indices(d_px: np.ndarray, name: str) -> tuple[int, np.ndarray, float]:
    """Number of steps M, each image's step index and the first offset, from commanded offsets."""
    levels = np.unique(np.round(d_px, 6))
    m = len(levels)
    if m < 1 or not np.allclose(np.diff(levels), 1.0 / m, atol=1e-6):
        raise AnalysisError(
            f"commanded {name} offsets {levels.tolist()} are not M equal steps of 1/M px; "
            "command the grid -0.5, -0.5 + 1/M, ... (M steps over one pixel)."
        )
    idx = np.round((d_px - levels[0]) * m).astype(int)
    return m, idx, float(levels[0])


def interleave(
    images: np.ndarray, dx_px: np.ndarray, dy_px: np.ndarray, star_x: float, star_y: float
) -> tuple[np.ndarray, int, float, float]:
    """Eq. 4: interleave grid images displaced by the commanded steps into one table.

    Parameters
    ----------
    images : array [M*M, h, w]
        Grid images (ADU).
    dx_px, dy_px : arrays [M*M]
        Commanded spot displacements (px).
    star_x, star_y : float
        Reference star position in window coordinates (px).

    Returns
    -------
    table : array [M*h, M*w]
        The interleaved samples.
    m : int
        Oversampling M.
    u0_px, v0_px : float
        Origin of the table (px) relative to the reference position.
    """
    k_img, h, w = images.shape
    mx, ix, dx0 = _grid_indices(np.asarray(dx_px, float), "x")
    my, iy, dy0 = _grid_indices(np.asarray(dy_px, float), "y")
    if mx != my or k_img != mx * my or len({(a, b) for a, b in zip(ix, iy, strict=True)}) != k_img:
        raise AnalysisError(
            f"got {k_img} images on a {mx} x {my} grid; give exactly one image per grid node "
            "of a square M x M grid."
        )
    m = mx
    table = np.empty((h * m, w * m))
    for img, i, j in zip(images, ix, iy, strict=True):
        # u = c - star_x - d_i; sorted index k = c * M + (M - 1 - i).
        table[(m - 1 - j) :: m, (m - 1 - i) :: m] = img
    u0 = -star_x - (dx0 + (m - 1) / m)
    v0 = -star_y - (dy0 + (m - 1) / m)
    return table, m, u0, v0


def _normalised(
    table: np.ndarray,
    m: int,
    u0: float,
    v0: float,
    flux: float,
    provenance: dict,
    half_width: float | None,
) -> ReferenceEpsf:
    total = table.sum()
    if not total > 0:
        raise AnalysisError(
            "the reference images hold no signal; check the lamp, exposure and dark subtraction."
        )
    samples = table * (m * m / total)
    rows, cols = samples.shape
    u = u0 + np.arange(cols) / m
    v = v0 + np.arange(rows) / m
    cx = float(np.sum(samples * u[None, :]) / samples.sum())
    cy = float(np.sum(samples * v[:, None]) / samples.sum())
    return ReferenceEpsf(samples, m, u0, v0, cx, cy, flux, provenance, half_width)


def build_reference_epsf(
    images: np.ndarray,
    dx_px: np.ndarray,
    dy_px: np.ndarray,
    star_x: float | None = None,
    star_y: float | None = None,
    half_width: float | None = None,
    actual: GridOffsets | None = None,
) -> ReferenceEpsf:
    """Reference ePSF (eq. 4) from the images of an M x M grid of sub-pixel spot positions.

    Parameters
    ----------
    images : array [M*M, h, w]
        Averaged, dark-subtracted grid images (ADU).
    dx_px, dy_px : arrays [M*M]
        Their commanded spot displacements (px on the detector).
    star_x, star_y : float or None
        Reference star position in window coordinates (px; default: the window centre).
    half_width : float or None
        Lanczos half-width (samples) of the interpolation kernel; None: the plain sinc.
    actual : GridOffsets or None
        Each image's actual offset and relative flux, measured rather than trusted from the
        commanded steps and a steady lamp (e.g. by `epsf_model.register_with_pupil_model`):
        each image is then divided by its relative flux and moved to its nominal grid node by a
        first-order Taylor step.

    Returns
    -------
    ReferenceEpsf
        The interleaved table (1/M px spacing) and its provenance.
    """
    imgs = np.asarray(images, dtype=float)
    if imgs.ndim != 3:
        raise AnalysisError(f"images must be [M*M, h, w], got shape {imgs.shape}.")
    h, w = imgs.shape[1:]
    sx = (w - 1) / 2.0 if star_x is None else float(star_x)
    sy = (h - 1) / 2.0 if star_y is None else float(star_y)
    dx = np.asarray(dx_px, float)
    dy = np.asarray(dy_px, float)
    fluxes = imgs.sum(axis=(1, 2))
    prov: dict[str, Any] = {
        "method": "interleave (Cao et al. eq. 4)",
        "window_px": [int(w), int(h)],
        "star_x_px": sx,
        "star_y_px": sy,
        "dx_commanded_px": dx.tolist(),
        "dy_commanded_px": dy.tolist(),
        "image_flux_adu": fluxes.tolist(),
    }
    table, m, u0, v0 = interleave(imgs, dx, dy, sx, sy)
    if actual is not None:
        table = corrected_table(imgs, dx, dy, sx, sy, actual)
        prov.update(
            method="interleave at estimated offsets (Taylor step to the nominal grid)",
            dx_estimated_px=np.asarray(actual.dx_px).tolist(),
            dy_estimated_px=np.asarray(actual.dy_px).tolist(),
            relative_flux=np.asarray(actual.relative_flux).tolist(),
            offsets_method=actual.method,
        )
    return _normalised(table, m, u0, v0, float(fluxes.mean()), prov, half_width)


def corrected_table(
    images: np.ndarray,
    dx_px: np.ndarray,
    dy_px: np.ndarray,
    star_x: float,
    star_y: float,
    actual: GridOffsets,
    n_iter: int = 3,
) -> np.ndarray:
    """Interleaved table at the nominal grid from images at ``actual`` offsets and fluxes:
    ``f(nominal) = f(actual + e) ~ g + e . grad f`` with ``e = actual - commanded``, the
    gradient taken from the table itself. If ``actual`` carries ``images_at_nominal`` (moved
    with a model), those are interleaved instead.

    Parameters
    ----------
    images, dx_px, dy_px, star_x, star_y
        As `interleave` takes them ([M*M, h, w] ADU; [M*M] px; px).
    actual : GridOffsets
        Each image's actual offset (px) and relative flux.
    n_iter : int
        Iterations of the gradient step.

    Returns
    -------
    array [M*h, M*w]
        The corrected table.
    """
    if actual.images_at_nominal is not None:
        return interleave(
            np.asarray(actual.images_at_nominal, float), dx_px, dy_px, star_x, star_y
        )[0]
    imgs = np.asarray(images, float) / np.asarray(actual.relative_flux, float)[:, None, None]
    ex = np.asarray(actual.dx_px, float) - dx_px
    ey = np.asarray(actual.dy_px, float) - dy_px
    table, m, _, _ = interleave(imgs, dx_px, dy_px, star_x, star_y)
    _, ix, _ = _grid_indices(dx_px, "x")
    _, iy, _ = _grid_indices(dy_px, "y")
    for _ in range(n_iter):
        grad_y, grad_x = np.gradient(table, 1.0 / m)
        corrected = np.empty_like(imgs)
        for k in range(len(imgs)):
            sl = (slice(m - 1 - iy[k], None, m), slice(m - 1 - ix[k], None, m))
            corrected[k] = imgs[k] + ex[k] * grad_x[sl] + ey[k] * grad_y[sl]
        table = interleave(corrected, dx_px, dy_px, star_x, star_y)[0]
    return table


@dataclass
class EpsfSpectrum:
    """2-D power spectrum of a reference ePSF and its aliasing diagnostics.

    ``power`` is ``|FFT(samples)|**2 / |FFT|**2 at 0`` (fft-shifted, ``[rows, cols]``) at
    ``freq_x_cpp, freq_y_cpp`` (cycles/px). Energy above the grid's Nyquist frequency
    ``M / 2`` cannot be measured on the grid itself: it is extrapolated from a power law
    ``P(k) ~ k**slope`` fitted to the radial spectrum between 0.35 and 0.85 of Nyquist.
    ``fraction_above`` maps an oversampling M' to the energy fraction above ``M' / 2``
    (measured below ``M / 2``, extrapolated above); ``recommended_m`` is the smallest M' with a
    fraction below ``threshold`` (None if none up to 32).
    """

    freq_x_cpp: np.ndarray
    freq_y_cpp: np.ndarray
    power: np.ndarray
    radial_k_cpp: np.ndarray
    radial_power: np.ndarray
    nyquist_cpp: float
    slope: float
    fraction_above_nyquist: float
    fraction_above: dict[int, float]
    threshold: float
    recommended_m: int | None

    @property
    def enough(self) -> bool:
        return self.fraction_above_nyquist <= self.threshold


def epsf_spectrum(reference: ReferenceEpsf, threshold: float = 1e-5) -> EpsfSpectrum:
    """Spectrum of the reference ePSF, its energy above the grid's Nyquist frequency and the
    smallest oversampling M whose Nyquist frequency leaves less than ``threshold`` of the energy
    above it.

    Parameters
    ----------
    reference : ReferenceEpsf
        The reference ePSF (at least 5 px wide).
    threshold : float
        Largest energy fraction above Nyquist that counts as unaliased.

    Returns
    -------
    EpsfSpectrum
        The spectrum (cycles/px), the power-law slope and the fractions above Nyquist per M.

    Raises
    ------
    AnalysisError
        The reference is too small for the power-law fit.
    """
    s = reference.samples
    m = reference.oversampling
    rows, cols = s.shape
    spec = np.fft.fftshift(np.abs(np.fft.fft2(s)) ** 2)
    spec /= spec.max()
    fx = np.fft.fftshift(np.fft.fftfreq(cols, d=1.0 / m))
    fy = np.fft.fftshift(np.fft.fftfreq(rows, d=1.0 / m))
    k = np.hypot(fx[None, :], fy[:, None])
    dk = m / max(rows, cols)
    edges = np.arange(0.0, k.max() + dk, dk)
    idx = np.digitize(k.ravel(), edges) - 1
    counts = np.bincount(idx, minlength=len(edges))
    sums = np.bincount(idx, weights=spec.ravel(), minlength=len(edges))
    keep = counts > 0
    kr = (edges + 0.5 * dk)[keep]
    pr = sums[keep] / counts[keep]
    k_nyq = m / 2.0
    band = (kr > 0.35 * k_nyq) & (kr < 0.85 * k_nyq) & (pr > 0)
    if band.sum() < 2:
        raise AnalysisError("reference too small for a spectrum fit; use a window of >= 5 px.")
    slope, icpt = np.polyfit(np.log(kr[band]), np.log(pr[band]), 1)
    cell = (m / cols) * (m / rows)  # area of one frequency bin
    inside = k <= k_nyq
    measured = spec[inside].sum() * cell

    def tail(k0: float) -> float:
        # integral_{k0}^{inf} A k^slope 2 pi k dk (diverges for slope >= -2: report 1)
        if slope >= -2.0:
            return np.inf
        return 2 * np.pi * np.exp(icpt) * k0 ** (slope + 2) / -(slope + 2)

    total = measured + tail(k_nyq)
    fractions: dict[int, float] = {}
    for mm in range(1, 33):
        kn = mm / 2.0
        if kn < k_nyq:
            above = spec[(k > kn) & inside].sum() * cell + tail(k_nyq)
        else:
            above = tail(kn)
        fractions[mm] = float(min(above / total, 1.0)) if np.isfinite(total) else 1.0
    rec = next((mm for mm in sorted(fractions) if fractions[mm] <= threshold), None)
    return EpsfSpectrum(
        fx, fy, spec, kr, pr, k_nyq, float(slope), fractions[m], fractions, threshold, rec
    )
