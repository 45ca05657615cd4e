"""Star-spot rendering: optical PSF integrated over each pixel's active area, at any position.

Method (exact to rounding, see docs/architecture.md for the pixel convention): the effective PSF
(ePSF = optical PSF correlated with the pixel response) is band-limited, so its Fourier series
with period ``L = period_px`` pixels, ``H_e(k / L) = OTF * conj(FT of the active area)``, holds it
completely. For pixels at integer positions the series folds onto ``L`` frequencies per axis:
writing ``k = m + n L``, pixel ``j`` of an ``L x L`` box with the star at ``x'`` (box coordinates):

    e(j - x') = (1 / L^2) sum_m exp(2 pi i m j / L) exp(-2 pi i m x' / L)
                sum_n H_e(m + n L) exp(-2 pi i n x')

i.e. a contraction of a cached 4-D array with two phase vectors and one ``L x L`` inverse FFT.
The box is the ``L x L`` block of pixels with ``-L/2 <= c - x < L/2``; pixels of the window
outside it are further than L/2 from the star and set to 0.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from math import ceil, floor

import numpy as np
import scipy.optimize
import scipy.special

from station.errors import ConfigError

from .geometry import roi_bounds
from .optics import OpticalTransfer, OpticsSpec, optical_transfer


@dataclass(frozen=True)
class PixelSpec:
    """Pixel: pitch (um), centred square active area of side ``sqrt(fill_factor)`` px, or an
    intra-pixel response map ``[n, n]`` (rows along y, row 0 at the pixel's top edge y = -0.5,
    piecewise constant cells, values = relative sensitivity 0..1) that replaces the square.

    `response_gradient_per_px` (gx, gy): linear sensitivity ``1 + gx u + gy v`` across the
    square active area (u, v px from the pixel centre; mean 1). `diffusion_sigma_px`: charge
    diffusion, a Gaussian kernel of this sigma (px) convolved before the pixel collects."""

    pitch_um: float
    fill_factor: float = 1.0
    response_map: np.ndarray | None = field(default=None, compare=False)
    response_gradient_per_px: tuple[float, float] = (0.0, 0.0)
    diffusion_sigma_px: float = 0.0

    def __post_init__(self) -> None:
        problems = []
        if not self.pitch_um > 0:
            problems.append(f"pixel.pitch_um: must be > 0, got {self.pitch_um}")
        if not 0.0 < self.fill_factor <= 1.0:
            problems.append(f"pixel.fill_factor: must be in (0, 1], got {self.fill_factor}")
        if self.response_map is not None:
            rmap = np.asarray(self.response_map)
            if rmap.ndim != 2 or rmap.shape[0] != rmap.shape[1] or rmap.shape[0] < 1:
                problems.append(f"pixel.response_map: must be square [n, n], got {rmap.shape}")
            elif not np.all(np.isfinite(rmap)) or rmap.min() < 0 or not rmap.max() > 0:
                problems.append("pixel.response_map: values must be finite, >= 0, not all 0")
            if self.fill_factor != 1.0:
                problems.append("pixel.fill_factor: leave at 1.0 when a response_map is given")
            if any(self.response_gradient_per_px):
                problems.append("pixel.response_gradient_per_px: put the gradient in the map")
        gx, gy = self.response_gradient_per_px
        if not (abs(gx) + abs(gy)) * np.sqrt(self.fill_factor) / 2 <= 1.0:
            problems.append(
                "pixel.response_gradient_per_px: the response 1 + gx u + gy v must stay >= 0 on "
                f"the active area (|gx| + |gy| <= 2 / side), got {self.response_gradient_per_px}"
            )
        if not self.diffusion_sigma_px >= 0.0:
            problems.append(
                f"pixel.diffusion_sigma_px: must be >= 0, got {self.diffusion_sigma_px}"
            )
        if problems:
            raise ConfigError(problems, source="PixelSpec")


def pixel_transfer(pixel: PixelSpec, fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
    """Fourier transform of the pixel's active-area response at frequencies (cycles/px),
    complex [len(fy), len(fx)]; its value at f = 0 is the active-area fraction. Charge
    diffusion multiplies it by the Gaussian's transform ``exp(-2 pi^2 sigma^2 f^2)``."""
    if pixel.response_map is None:
        side = np.sqrt(pixel.fill_factor)
        tx, ty = side * np.sinc(side * fx), side * np.sinc(side * fy)
        transfer = np.outer(ty, tx).astype(np.complex128)
        gx, gy = pixel.response_gradient_per_px
        if gx != 0.0 or gy != 0.0:
            transfer += gx * np.outer(ty, _moment_transfer(side, fx))
            transfer += gy * np.outer(_moment_transfer(side, fy), tx)
    else:
        rmap = np.asarray(pixel.response_map, dtype=np.float64)
        n = rmap.shape[0]
        centres = -0.5 + (np.arange(n) + 0.5) / n
        ey = np.exp(-2j * np.pi * np.outer(fy, centres)) * np.sinc(fy / n)[:, None] / n
        ex = np.exp(-2j * np.pi * np.outer(fx, centres)) * np.sinc(fx / n)[:, None] / n
        transfer = ey @ rmap @ ex.T
    sigma = pixel.diffusion_sigma_px
    if sigma > 0.0:
        transfer *= np.outer(
            np.exp(-2 * (np.pi * sigma * fy) ** 2), np.exp(-2 * (np.pi * sigma * fx) ** 2)
        )
    return transfer


def _moment_transfer(side: float, f: np.ndarray) -> np.ndarray:
    """Transform of ``u`` on ``|u| <= side / 2``: ``(i / 2 pi) d/df [side sinc(side f)]``."""
    x = side * np.asarray(f, dtype=np.float64)
    safe = np.where(x == 0.0, 1.0, x)
    dsinc = np.where(x == 0.0, 0.0, (np.cos(np.pi * x) - np.sinc(x)) / safe)
    return 1j / (2 * np.pi) * side**2 * dsinc


def _response_centroid_px(pixel: PixelSpec) -> tuple[float, float]:
    """Centroid (x, y) of the active-area response about the pixel centre, px (a gradient g on a
    square of side s moves it by ``g s^2 / 12``; diffusion is symmetric and does not)."""
    if pixel.response_map is None:
        side2 = pixel.fill_factor
        gx, gy = pixel.response_gradient_per_px
        return gx * side2 / 12.0 + 0.0, gy * side2 / 12.0 + 0.0
    rmap = np.asarray(pixel.response_map, dtype=np.float64)
    centres = -0.5 + (np.arange(rmap.shape[0]) + 0.5) / rmap.shape[0]
    total = rmap.sum()
    return float((rmap.sum(axis=0) * centres).sum() / total), float(
        (rmap.sum(axis=1) * centres).sum() / total
    )


@dataclass(frozen=True)
class _EpsfState:
    """Folded ePSF spectrum ``t[n_y, m_y, n_x, m_x] = H_e((m + n L) / L)`` for n in [-N, N)."""

    folded: np.ndarray
    n_blocks: int
    optical_centroid_px: tuple[float, float]


class SpotRenderer:
    """Expected electrons per pixel of a star spot, for one lens and one pixel design.

    The ePSF is computed once per optical state and cached (LRU of `cache_size` states): the
    state is the field position quantised to `field_step` (only when the lens has field terms)
    and the Z defocus quantised to `defocus_step_waves` waves RMS. `period_px` (>= 32) is the
    period of the frequency grid; windows larger than it are rendered, but pixels more than
    period_px / 2 from the star are 0.
    """

    def __init__(
        self,
        optics: OpticsSpec,
        pixel: PixelSpec,
        defocus_waves_per_mm: float = 0.0,
        *,
        period_px: int = 32,
        field_step: float = 0.02,
        defocus_step_waves: float = 0.001,
        cache_size: int = 24,
    ) -> None:
        if int(period_px) != period_px or period_px < 32:
            raise ValueError(f"period_px must be an integer >= 32, got {period_px}")
        if not (field_step > 0 and defocus_step_waves > 0 and cache_size >= 1):
            raise ValueError("field_step, defocus_step_waves must be > 0 and cache_size >= 1")
        self.optics = optics
        self.pixel = pixel
        self.defocus_waves_per_mm = float(defocus_waves_per_mm)
        self.period_px = int(period_px)
        self.field_step = float(field_step)
        self.defocus_step_waves = float(defocus_step_waves)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[tuple[float, float, float], _EpsfState] = OrderedDict()
        self._lock = threading.Lock()

    # ----- optical state -------------------------------------------------------------------
    def state_key(
        self, field: tuple[float, float] = (0.0, 0.0), defocus_mm: float = 0.0
    ) -> tuple[float, float, float]:
        """Quantised (hx, hy, defocus waves RMS) actually used for this field and Z offset."""
        if self.optics.field_zernike_waves_rms:
            hx = round(field[0] / self.field_step) * self.field_step
            hy = round(field[1] / self.field_step) * self.field_step
        else:
            hx = hy = 0.0
        waves = self.defocus_waves_per_mm * defocus_mm
        waves = round(waves / self.defocus_step_waves) * self.defocus_step_waves
        return (hx + 0.0, hy + 0.0, waves + 0.0)

    def optical_transfer(
        self, field: tuple[float, float] = (0.0, 0.0), defocus_mm: float = 0.0
    ) -> OpticalTransfer:
        """Band OTF of the (quantised) optical state; not cached (about 0.2 s per wavelength)."""
        hx, hy, waves = self.state_key(field, defocus_mm)
        zernike = self.optics.zernike_at((hx, hy), waves)
        return optical_transfer(self.optics, zernike, self.pixel.pitch_um, self.period_px)

    def _state(self, field: tuple[float, float], defocus_mm: float) -> _EpsfState:
        key = self.state_key(field, defocus_mm)
        with self._lock:
            state = self._cache.get(key)
            if state is not None:
                self._cache.move_to_end(key)
                return state
        state = self._build_state(key)
        with self._lock:
            self._cache[key] = state
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return state

    def _build_state(self, key: tuple[float, float, float]) -> _EpsfState:
        zernike = self.optics.zernike_at((key[0], key[1]), key[2])
        transfer = optical_transfer(self.optics, zernike, self.pixel.pitch_um, self.period_px)
        lp = self.period_px
        n_blocks = int(ceil((transfer.k_max + 1) / lp))
        k = np.arange(-n_blocks * lp, n_blocks * lp)  # k = m + n L, n in [-N, N)
        f = k / lp
        epsf = np.zeros((k.size, k.size), dtype=np.complex128)
        inner = slice(n_blocks * lp - transfer.k_max, n_blocks * lp + transfer.k_max + 1)
        epsf[inner, inner] = transfer.otf
        epsf *= np.conj(pixel_transfer(self.pixel, f, f))
        folded = epsf.reshape(2 * n_blocks, lp, 2 * n_blocks, lp)
        return _EpsfState(folded, n_blocks, transfer.centroid_px)

    # ----- rendering ------------------------------------------------------------------------
    def render(
        self,
        x_px: float,
        y_px: float,
        roi: tuple[int, int, int, int],
        flux_e: float,
        field: tuple[float, float] = (0.0, 0.0),
        defocus_mm: float = 0.0,
    ) -> np.ndarray:
        """Expected electrons per pixel, float64 [rows, cols], in roi = (col0, row0, width,
        height), star chief ray at sensor position (x_px, y_px) (pixel centres at integers).

        flux_e: total electrons of the spot on an infinite detector with fill factor 1 (the
        inactive fraction of each pixel is lost). field: normalised field (hx, hy) for the
        field-dependent terms. defocus_mm: Z offset, adds defocus_waves_per_mm * defocus_mm waves
        RMS of defocus (Noll 4).
        """
        col0, row0, width, height = roi_bounds(roi)
        if not (np.isfinite(x_px) and np.isfinite(y_px) and np.isfinite(flux_e) and flux_e >= 0):
            raise ValueError(
                f"star at ({x_px}, {y_px}) with flux {flux_e} e-: position must be finite and "
                "flux >= 0 (a NaN position means the star is behind the sensor)"
            )
        out = np.zeros((height, width), dtype=np.float64)
        lp = self.period_px
        bx0 = ceil(x_px - lp / 2)  # box of pixels with -L/2 <= c - x < L/2
        by0 = ceil(y_px - lp / 2)
        c_lo, c_hi = max(col0, bx0), min(col0 + width, bx0 + lp)
        r_lo, r_hi = max(row0, by0), min(row0 + height, by0 + lp)
        if c_lo >= c_hi or r_lo >= r_hi or flux_e == 0.0:
            return out
        box = self._render_box(x_px - bx0, y_px - by0, self._state(field, defocus_mm))
        out[r_lo - row0 : r_hi - row0, c_lo - col0 : c_hi - col0] = box[
            r_lo - by0 : r_hi - by0, c_lo - bx0 : c_hi - bx0
        ]
        out *= flux_e
        np.maximum(out, 0.0, out=out)  # rounding-level negatives in the far tails
        return out

    def _render_box(self, xb: float, yb: float, state: _EpsfState) -> np.ndarray:
        """ePSF at the L x L box pixels, star at box coordinates (xb, yb), unit flux."""
        lp = self.period_px
        n = np.arange(-state.n_blocks, state.n_blocks)
        m = np.arange(lp)
        # integer n: exp(-2 pi i n x) only depends on frac(x); reduce for accurate phases
        phase_ny = np.exp(-2j * np.pi * n * (yb - floor(yb)))
        phase_nx = np.exp(-2j * np.pi * n * (xb - floor(xb)))
        folded = state.folded.reshape(n.size, -1)
        partial = (phase_ny @ folded).reshape(lp, n.size, lp)
        g = partial.transpose(0, 2, 1) @ phase_nx
        g *= np.outer(np.exp(-2j * np.pi * m * yb / lp), np.exp(-2j * np.pi * m * xb / lp))
        return np.fft.ifft2(g).real

    # ----- truth about the spot -------------------------------------------------------------
    def spot_centroid_offset_px(
        self, field: tuple[float, float] = (0.0, 0.0), defocus_mm: float = 0.0
    ) -> tuple[float, float]:
        """True centroid of the rendered spot minus (x_px, y_px), px: optical PSF centroid (coma
        etc.) minus the active-area response centroid. Computed over the period_px box about the
        star; the far tails beyond it shift the infinite-window centroid by ~1e-4 px."""
        ox, oy = self._state(field, defocus_mm).optical_centroid_px
        rx, ry = _response_centroid_px(self.pixel)
        return ox - rx, oy - ry

    def optical_psf_ee_radius_px(
        self,
        fraction: float = 0.6827,
        field: tuple[float, float] = (0.0, 0.0),
        defocus_mm: float = 0.0,
    ) -> float:
        """Radius (px) of the circle about the optical PSF's centroid holding `fraction` of its
        energy (optical PSF only, no pixel), from the OTF by the exact circle transform."""
        if not 0.0 < fraction < 1.0:
            raise ValueError(f"fraction must be in (0, 1), got {fraction}")
        transfer = self.optical_transfer(field, defocus_mm)
        lp, kmax = self.period_px, transfer.k_max
        f = np.arange(-kmax, kmax + 1) / lp
        fx, fy = np.meshgrid(f, f)
        rho = np.hypot(fx, fy)
        keep = np.abs(transfer.otf) > 0
        cx, cy = transfer.centroid_px
        coeff = (transfer.otf * np.exp(2j * np.pi * (fx * cx + fy * cy)))[keep].real / lp**2
        rho_k = rho[keep]
        zero = rho_k == 0
        rho_safe = np.where(zero, 1.0, rho_k)

        def energy(r: float) -> float:
            disc = r * scipy.special.j1(2 * np.pi * r * rho_k) / rho_safe
            disc[zero] = np.pi * r * r
            return float(coeff @ disc) - fraction

        return float(scipy.optimize.brentq(energy, 1e-4, 0.45 * lp, xtol=1e-6))


def grid_offsets_px(steps_per_pixel: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A reference grid's M x M sub-pixel offsets (dx, dy) px, -0.5 + k / M, x fastest."""
    offs = -0.5 + np.arange(steps_per_pixel) / steps_per_pixel
    dx, dy = np.meshgrid(offs, offs)
    return dx.ravel(), dy.ravel()


def grid_images(
    renderer: SpotRenderer,
    x_px: float,
    y_px: float,
    roi: tuple[int, int, int, int],
    flux_e: float,
    steps_per_pixel: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A reference grid's images, noise free: the star at (x_px + dx, y_px + dy) for the M x M
    sub-pixel offsets dx, dy = -0.5 + k / M px (x fastest), each rendered in `roi` with
    `flux_e` electrons (`SpotRenderer.render`). Returns (images [M*M, rows, cols], dx, dy)."""
    dx, dy = grid_offsets_px(steps_per_pixel)
    imgs = np.array([renderer.render(x_px + a, y_px + b, roi, flux_e) for a, b in zip(dx, dy)])
    return imgs, dx, dy
