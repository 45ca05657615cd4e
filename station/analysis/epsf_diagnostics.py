"""Is the reference grid fine enough? Spectrum of a reference ePSF and its aliased energy.

A reference sampled every 1/M px holds frequencies up to its Nyquist limit M/2 cycles/px;
energy of the continuous ePSF above that limit is folded back (aliased) and cannot be seen
directly. The radial power spectrum of the samples is fitted, over the upper part of the
band, by an exponential decay ``P(f) = exp(a + b f)`` and the tail beyond the limit is
integrated in closed form. The same tail gives the energy above the Nyquist limit of any
other M, hence the smallest M whose aliased fraction is below `tolerance`.
Frequencies in cycles per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.analysis.epsf import ReferenceEpsf


@dataclass(frozen=True)
class EpsfDiagnostics:
    """Radial spectrum and the aliasing verdict of one reference ePSF."""

    frequency_cyc_px: np.ndarray  # radial frequency bins (centres)
    spectrum: np.ndarray  # radially averaged power, normalised to 1 at f = 0
    nyquist_cyc_px: float
    energy_above_nyquist: float  # fraction of the 2-D power beyond the grid's Nyquist limit
    recommended_m: int
    m_sufficient: bool


def _tail_fraction(f_limit, a, b, total_in_band) -> float:
    """Fraction of 2-D power beyond radius `f_limit` for P(f) = exp(a + b f), b < 0."""
    # integral_{f0}^inf exp(a + b f) 2 pi f df = 2 pi exp(a + b f0) (1 - b f0) / b^2
    tail = 2 * np.pi * np.exp(a + b * f_limit) * (1 - b * f_limit) / b**2
    return float(tail / (total_in_band + tail))


def epsf_diagnostics(
    reference: ReferenceEpsf, tolerance: float = 1e-3, max_m: int = 16
) -> EpsfDiagnostics:
    """Spectrum, energy above the Nyquist limit, and the M that would be enough."""
    samples = np.asarray(reference.samples, dtype=float)
    m = reference.oversampling
    size = 4 * max(samples.shape)
    power = np.abs(np.fft.fftshift(np.fft.fft2(samples, s=(size, size)))) ** 2
    freq = np.fft.fftshift(np.fft.fftfreq(size, d=1.0 / m))  # cycles per pixel
    fx, fy = np.meshgrid(freq, freq)
    radius = np.hypot(fx, fy)
    nyquist = m / 2.0
    edges = np.linspace(0.0, nyquist, 33)
    centres = 0.5 * (edges[1:] + edges[:-1])
    index = np.digitize(radius.ravel(), edges) - 1
    valid = (index >= 0) & (index < len(centres))
    sums = np.bincount(index[valid], power.ravel()[valid], len(centres))
    counts = np.bincount(index[valid], minlength=len(centres))
    spectrum = sums / np.maximum(counts, 1)
    spectrum = spectrum / spectrum[0]
    # Density per unit area of the frequency plane, for the 2-D integral of the tail.
    cell = (freq[1] - freq[0]) ** 2
    in_band = float(power[radius <= nyquist].sum() * cell)
    density = spectrum * power.max() * 1.0
    band = (centres > 0.3 * nyquist) & (centres < 0.95 * nyquist) & (spectrum > 0)
    b, a = np.polyfit(centres[band], np.log(density[band]), 1)
    if b >= 0:  # no decay seen: the grid is certainly too coarse
        return EpsfDiagnostics(centres, spectrum, nyquist, 1.0, max_m, False)
    fraction = _tail_fraction(nyquist, a, b, in_band)
    recommended = max_m
    for candidate in range(2, max_m + 1):
        if _tail_fraction(candidate / 2.0, a, b, in_band) < tolerance:
            recommended = candidate
            break
    return EpsfDiagnostics(
        frequency_cyc_px=centres,
        spectrum=spectrum,
        nyquist_cyc_px=nyquist,
        energy_above_nyquist=fraction,
        recommended_m=recommended,
        m_sufficient=fraction < tolerance,
    )
