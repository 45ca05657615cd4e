"""Fraunhofer optics of the simulated lens: Zernike wavefront on a circular pupil -> OTF.

The optical transfer function (OTF) is computed on the frequency grid ``f = k / period_px``
cycles/pixel (k integer), which is the Fourier series of the PSF periodised with period
``period_px`` pixels. It is the (normalised) autocorrelation of the pupil function, evaluated by
FFT: the pupil is sampled so that one pupil sample is one grid frequency step, hence exact on the
grid and band-limited to the cut-off ``1 / (lambda N)`` (``pitch / (lambda N)`` cycles/pixel).
Orientation: pupil x maps to image x (columns), pupil y to image y (rows).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from math import ceil

import numpy as np
import scipy.fft

from station.errors import ConfigError

from .zernike import wavefront_waves

DEFOCUS_NOLL = 4


@dataclass(frozen=True)
class OpticsSpec:
    """Lens: F-number, spectral band (wavelengths in nm, relative spot energy per wavelength),
    wavefront (Noll index -> waves RMS), central obscuration (fraction of pupil diameter), and
    extra Zernike terms reached at the field edge, scaled by ``(h / h_max)^2 = hx^2 + hy^2``
    (or by ``(h / h_max)^p`` with p from `field_zernike_power`, Noll index -> p).

    Pupil mask extras: `spider_vanes` radial vanes of width `spider_width` (fraction of the
    pupil diameter) from the centre to the rim, the first at `spider_angle_deg` from pupil x,
    the others evenly spaced (4 vanes = a cross); a Gaussian amplitude taper
    ``exp(-a rho^2)`` whose amplitude at the rim is `apodisation_edge_amplitude` (1: none).
    `jitter_rms_px` (x, y): Gaussian line-of-sight jitter during the exposure (blur, px RMS)."""

    f_number: float
    wavelengths_nm: tuple[float, ...]
    weights: tuple[float, ...]
    zernike_waves_rms: Mapping[int, float] = field(default_factory=dict)
    obscuration: float = 0.0
    field_zernike_waves_rms: Mapping[int, float] = field(default_factory=dict)
    field_zernike_power: Mapping[int, float] = field(default_factory=dict)
    spider_vanes: int = 0
    spider_width: float = 0.0
    spider_angle_deg: float = 0.0
    apodisation_edge_amplitude: float = 1.0
    jitter_rms_px: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        problems = []
        if not self.f_number > 0:
            problems.append(f"optics.f_number: must be > 0, got {self.f_number}")
        if len(self.wavelengths_nm) == 0 or len(self.wavelengths_nm) != len(self.weights):
            problems.append(
                "optics.wavelengths_nm / optics.weights: need the same, non-zero length, got "
                f"{len(self.wavelengths_nm)} and {len(self.weights)}"
            )
        if any(not w > 0 for w in self.wavelengths_nm):
            problems.append(f"optics.wavelengths_nm: must all be > 0, got {self.wavelengths_nm}")
        if any(w < 0 for w in self.weights) or not sum(self.weights) > 0:
            problems.append(f"optics.weights: must be >= 0 with a positive sum, got {self.weights}")
        if not 0.0 <= self.obscuration < 1.0:
            problems.append(f"optics.obscuration: must be in [0, 1), got {self.obscuration}")
        if int(self.spider_vanes) != self.spider_vanes or self.spider_vanes < 0:
            problems.append(
                f"optics.spider_vanes: must be an integer >= 0, got {self.spider_vanes}"
            )
        if not 0.0 <= self.spider_width < 0.5:
            problems.append(f"optics.spider_width: must be in [0, 0.5), got {self.spider_width}")
        if not 0.0 < self.apodisation_edge_amplitude <= 1.0:
            problems.append(
                "optics.apodisation_edge_amplitude: must be in (0, 1], got "
                f"{self.apodisation_edge_amplitude}"
            )
        if len(self.jitter_rms_px) != 2 or any(not s >= 0 for s in self.jitter_rms_px):
            problems.append(f"optics.jitter_rms_px: must be (x, y) >= 0, got {self.jitter_rms_px}")
        for key in ("zernike_waves_rms", "field_zernike_waves_rms"):
            bad = [j for j in getattr(self, key) if int(j) != j or j < 1]
            if bad:
                problems.append(f"optics.{key}: Noll indices must be integers >= 1, got {bad}")
        if problems:
            raise ConfigError(problems, source="OpticsSpec")

    def zernike_at(self, field_h: tuple[float, float], extra_defocus_waves: float = 0.0) -> dict:
        """Total Noll coefficients (waves RMS) at normalised field (hx, hy) plus extra defocus."""
        h2 = field_h[0] ** 2 + field_h[1] ** 2
        total: dict[int, float] = {int(j): float(c) for j, c in self.zernike_waves_rms.items()}
        for j, c in self.field_zernike_waves_rms.items():
            power = self.field_zernike_power.get(int(j), 2.0)
            scale = h2 if power == 2.0 else h2 ** (power / 2.0)
            total[int(j)] = total.get(int(j), 0.0) + scale * float(c)
        if extra_defocus_waves != 0.0:
            total[DEFOCUS_NOLL] = total.get(DEFOCUS_NOLL, 0.0) + extra_defocus_waves
        return {j: c for j, c in sorted(total.items()) if c != 0.0}


@dataclass(frozen=True)
class OpticalTransfer:
    """Band OTF on the grid ``f = k / period_px`` cycles/px, complex [2K+1, 2K+1] indexed
    ``[ky + K, kx + K]``, 1 at f = 0; `centroid_px` = (x, y) centroid of the optical PSF relative
    to the chief-ray point (zero Zernike tilt), in pixels."""

    otf: np.ndarray
    period_px: int
    centroid_px: tuple[float, float]

    @property
    def k_max(self) -> int:
        return (self.otf.shape[0] - 1) // 2


def cutoff_cycles_per_px(wavelength_nm: float, f_number: float, pitch_um: float) -> float:
    """OTF cut-off ``1 / (lambda N)`` expressed in cycles per pixel."""
    return pitch_um * 1e3 / (wavelength_nm * f_number)


@dataclass(frozen=True)
class PupilMask:
    """Amplitude mask of the pupil: obscuration, spiders and taper (see `OpticsSpec`)."""

    obscuration: float = 0.0
    spider_vanes: int = 0
    spider_width: float = 0.0
    spider_angle_deg: float = 0.0
    apodisation_edge_amplitude: float = 1.0

    @classmethod
    def of(cls, spec: OpticsSpec) -> PupilMask:
        return cls(
            spec.obscuration,
            spec.spider_vanes,
            spec.spider_width,
            spec.spider_angle_deg,
            spec.apodisation_edge_amplitude,
        )


def _pupil(radius_samples: float, mask: PupilMask, zernike: Mapping[int, float]) -> np.ndarray:
    """Complex pupil function on a square grid, unit-disc radius = `radius_samples` samples.

    The edges (rim, obscuration, vanes) are anti-aliased: amplitude ramps over one sample."""
    half = int(ceil(radius_samples)) + 1
    i = np.arange(-half, half + 1, dtype=np.float64)
    xx, yy = np.meshgrid(i, i)
    r_samples = np.hypot(xx, yy)
    amplitude = np.clip(radius_samples - r_samples + 0.5, 0.0, 1.0)
    if mask.obscuration > 0.0:
        amplitude *= np.clip(r_samples - mask.obscuration * radius_samples + 0.5, 0.0, 1.0)
    if mask.spider_vanes > 0 and mask.spider_width > 0.0:
        half_width = mask.spider_width * radius_samples  # width is a fraction of the diameter
        for k in range(int(mask.spider_vanes)):
            angle = np.radians(mask.spider_angle_deg) + 2.0 * np.pi * k / mask.spider_vanes
            along = xx * np.cos(angle) + yy * np.sin(angle)
            across = np.abs(yy * np.cos(angle) - xx * np.sin(angle))
            vane = np.clip(across - half_width + 0.5, 0.0, 1.0)
            amplitude *= np.where(along > 0.0, vane, 1.0)
    rho = r_samples / radius_samples
    if mask.apodisation_edge_amplitude < 1.0:
        amplitude *= mask.apodisation_edge_amplitude ** (rho**2)
    theta = np.arctan2(yy, xx)
    phase = 2.0 * np.pi * wavefront_waves(zernike, rho, theta)
    return amplitude * np.exp(1j * phase)


def monochromatic_otf(
    wavelength_nm: float,
    f_number: float,
    zernike: Mapping[int, float],
    mask: PupilMask,
    pitch_um: float,
    period_px: int,
    k_max: int,
) -> tuple[np.ndarray, tuple[float, float]]:
    """OTF [2k_max+1, 2k_max+1] (indexed [ky + k_max, kx + k_max], f = k / period_px cycles/px,
    normalised to 1 at f = 0) and PSF centroid (x, y) px of one wavelength."""
    # Pupil diameter in samples = cut-off in grid steps: one sample shift <-> one frequency step.
    diameter_samples = cutoff_cycles_per_px(wavelength_nm, f_number, pitch_um) * period_px
    pupil = _pupil(diameter_samples / 2.0, mask, zernike)
    n_fft = scipy.fft.next_fast_len(2 * pupil.shape[0] + 1)
    psf = np.abs(scipy.fft.fft2(pupil, s=(n_fft, n_fft))) ** 2  # PSF at u = s * period / n_fft
    otf_full = scipy.fft.fft2(psf)
    otf_full /= otf_full[0, 0]
    k = np.arange(-k_max, k_max + 1)
    otf = otf_full[np.ix_(k % n_fft, k % n_fft)]
    outside = np.hypot(*np.meshgrid(k, k)) > diameter_samples + 1.5
    otf[outside] = 0.0  # beyond the pupil-autocorrelation support: FFT rounding only
    u = np.fft.fftfreq(n_fft) * period_px  # wrapped sample positions in px
    if n_fft % 2 == 0:
        u[n_fft // 2] = 0.0  # the +-L/2 sample belongs to both sides: no net moment
    total = psf.sum()
    centroid = (
        float((psf.sum(axis=0) * u).sum() / total),
        float((psf.sum(axis=1) * u).sum() / total),
    )
    return otf, centroid


def optical_transfer(
    spec: OpticsSpec, zernike: Mapping[int, float], pitch_um: float, period_px: int
) -> OpticalTransfer:
    """Band OTF: weighted sum of the monochromatic OTFs (weights = relative spot energy), times
    the Gaussian jitter transfer ``exp(-2 pi^2 (sx^2 fx^2 + sy^2 fy^2))`` when jitter is set."""
    fc_max = max(cutoff_cycles_per_px(w, spec.f_number, pitch_um) for w in spec.wavelengths_nm)
    k_max = int(ceil(fc_max * period_px)) + 2
    weights = np.asarray(spec.weights, dtype=np.float64) / float(sum(spec.weights))
    otf = np.zeros((2 * k_max + 1, 2 * k_max + 1), dtype=np.complex128)
    cx = cy = 0.0
    mask = PupilMask.of(spec)
    for wavelength_nm, weight in zip(spec.wavelengths_nm, weights):
        if weight == 0.0:
            continue
        otf_w, (cx_w, cy_w) = monochromatic_otf(
            wavelength_nm, spec.f_number, zernike, mask, pitch_um, period_px, k_max
        )
        otf += weight * otf_w
        cx += weight * cx_w
        cy += weight * cy_w
    sx, sy = spec.jitter_rms_px
    if sx > 0.0 or sy > 0.0:
        f = np.arange(-k_max, k_max + 1) / period_px
        otf *= np.outer(np.exp(-2 * (np.pi * sy * f) ** 2), np.exp(-2 * (np.pi * sx * f) ** 2))
    return OpticalTransfer(otf=otf, period_px=period_px, centroid_px=(cx, cy))


HC_OVER_K_NM_K = 1.438776877e7  # second radiation constant h c / k, nm K


def blackbody_photons_per_nm(wavelength_nm: np.ndarray, temperature_k: float) -> np.ndarray:
    """Relative photon spectral radiance of a black body (photons / s / nm, arbitrary scale)."""
    lam = np.asarray(wavelength_nm, dtype=np.float64)
    return lam**-4 / np.expm1(HC_OVER_K_NM_K / (lam * temperature_k))


def sampled_band(
    range_nm: tuple[float, float],
    step_nm: float,
    photons_per_nm,
    qe_curve: tuple[tuple[float, float], ...] | None = None,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A continuous spectrum as lines: the bin midpoints of [lo, hi] in bins of at most
    `step_nm`, weight = photons_per_nm(midpoint) x QE(midpoint) (relative electrons; QE
    interpolated linearly in the `qe_curve` table of (nm, QE), 0 outside it)."""
    lo, hi = float(range_nm[0]), float(range_nm[1])
    if not (0 < lo < hi and step_nm > 0):
        raise ConfigError(
            [f"source spectrum: need 0 < lo < hi nm and step > 0, got {range_nm}, {step_nm}"],
            source="sampled_band",
        )
    n = int(ceil((hi - lo) / step_nm - 1e-9))
    mid = lo + (np.arange(n) + 0.5) * (hi - lo) / n
    weights = np.asarray(photons_per_nm(mid), dtype=np.float64)
    if qe_curve is not None:
        table = np.asarray(sorted(qe_curve), dtype=np.float64)
        weights = weights * np.interp(mid, table[:, 0], table[:, 1], left=0.0, right=0.0)
    if not (np.all(weights >= 0) and weights.sum() > 0):
        raise ConfigError(
            [f"source spectrum x QE over {lo}-{hi} nm is zero or negative: check the tables"],
            source="sampled_band",
        )
    return tuple(float(w) for w in mid), tuple(float(w) for w in weights / weights.sum())
