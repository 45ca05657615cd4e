"""Detector model: electrons -> noisy, saturated, digitised ADU frame.

Chain (per pixel): signal + background + dark -> Poisson shot noise -> full-well clip ->
non-linearity ``e + k e^2`` -> PRNU
(gain map fixed per sensor pixel from the detector seed) -> Gaussian read noise -> / gain ->
+ bias -> ADC (round, clip to [0, 2**bit_depth - 1]) -> uint16.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.errors import ConfigError

from .geometry import roi_bounds
from .rng import stream_key

_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


@dataclass(frozen=True)
class DetectorSpec:
    """Detector parameters (electrons, ADU, seconds); `nonlinearity_per_e` k: collected charge
    ``e -> e + k e^2`` (k < 0: the response sags, by ``k full_well_e`` relative at full well)."""

    quantum_efficiency: float = 0.6
    read_noise_e: float = 5.0
    dark_current_e_per_s: float = 1.0
    bias_adu: float = 100.0
    gain_e_per_adu: float = 1.0
    bit_depth: int = 12
    full_well_e: float = 20000.0
    prnu_rms: float = 0.0
    noise: bool = True  # False: the expected value, rounded (no shot or read noise)
    nonlinearity_per_e: float = 0.0

    def __post_init__(self) -> None:
        problems = []
        if not 0.0 < self.quantum_efficiency <= 1.0:
            problems.append(
                f"detector.quantum_efficiency: must be in (0, 1], got {self.quantum_efficiency}"
            )
        for key in ("read_noise_e", "dark_current_e_per_s", "bias_adu", "prnu_rms"):
            if not getattr(self, key) >= 0.0:
                problems.append(f"detector.{key}: must be >= 0, got {getattr(self, key)}")
        if not self.gain_e_per_adu > 0.0:
            problems.append(f"detector.gain_e_per_adu: must be > 0, got {self.gain_e_per_adu}")
        if not self.full_well_e > 0.0:
            problems.append(f"detector.full_well_e: must be > 0, got {self.full_well_e}")
        if not abs(self.nonlinearity_per_e) * self.full_well_e < 0.5:
            problems.append(
                "detector.nonlinearity_per_e: |k| x full_well_e must be < 0.5 (monotonic "
                f"response), got {self.nonlinearity_per_e}"
            )
        if int(self.bit_depth) != self.bit_depth or not 1 <= self.bit_depth <= 16:
            problems.append(f"detector.bit_depth: must be an integer 1..16, got {self.bit_depth}")
        if problems:
            raise ConfigError(problems, source="DetectorSpec")

    @property
    def adc_max_adu(self) -> int:
        return 2 ** int(self.bit_depth) - 1


def _splitmix64(z: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser, elementwise on uint64 (wrapping arithmetic)."""
    z = (z + np.uint64(0x9E3779B97F4A7C15)) & _MASK64
    z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK64
    z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK64
    return z ^ (z >> np.uint64(31))


def pixel_normal(seed: int, stream: str, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Standard-normal value fixed per sensor pixel (row, col) for (seed, stream): a counter-based
    hash (SplitMix64 + Box-Muller), so any window of the sensor sees the same values."""
    with np.errstate(over="ignore"):
        key = _splitmix64(np.uint64(seed) ^ (np.uint64(stream_key(stream)) << np.uint64(32)))
        index = (rows.astype(np.uint64) << np.uint64(32)) | cols.astype(np.uint64)
        h1 = _splitmix64(index ^ key)
        h2 = _splitmix64(h1 ^ np.uint64(0x632BE59BD9B4E019))
    u1 = ((h1 >> np.uint64(11)).astype(np.float64) + 0.5) / 2.0**53  # (0, 1)
    u2 = (h2 >> np.uint64(11)).astype(np.float64) / 2.0**53
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


class Detector:
    """A sensor of `width_px` x `height_px` pixels; `seed` fixes its PRNU pattern."""

    def __init__(self, spec: DetectorSpec, width_px: int, height_px: int, seed: int) -> None:
        if width_px < 1 or height_px < 1:
            raise ValueError(f"sensor size must be >= 1 x 1 px, got {width_px} x {height_px}")
        self.spec = spec
        self.width_px = int(width_px)
        self.height_px = int(height_px)
        self.seed = int(seed)

    def photons_to_electrons(self, photons: np.ndarray | float) -> np.ndarray | float:
        """Expected photo-electrons of an expected photon count (QE); shot noise comes later."""
        return photons * self.spec.quantum_efficiency

    def prnu_gain(self, roi: tuple[int, int, int, int]) -> np.ndarray:
        """Per-pixel response ``1 + prnu_rms * N(0, 1)`` of the window, float64 [rows, cols]."""
        col0, row0, width, height = roi_bounds(roi)
        if self.spec.prnu_rms == 0.0:
            return np.ones((height, width))
        rows, cols = np.mgrid[row0 : row0 + height, col0 : col0 + width]
        return 1.0 + self.spec.prnu_rms * pixel_normal(self.seed, "prnu", rows, cols)

    def expose(
        self,
        signal_e: np.ndarray,
        exposure_s: float,
        roi: tuple[int, int, int, int],
        rng: np.random.Generator,
        background_e: float | np.ndarray = 0.0,
    ) -> np.ndarray:
        """uint16 ADU [rows, cols] of one frame of the window `roi` (col0, row0, width, height).

        signal_e: expected signal electrons per pixel [rows, cols]; background_e: expected
        background electrons per pixel in this exposure (scalar or [rows, cols]); dark current
        adds dark_current_e_per_s * exposure_s. `rng` draws the shot and read noise.
        """
        col0, row0, width, height = roi_bounds(roi)
        signal = np.asarray(signal_e, dtype=np.float64)
        if signal.shape != (height, width):
            raise ValueError(f"signal_e shape {signal.shape} does not match roi {height} x {width}")
        if col0 < 0 or row0 < 0 or col0 + width > self.width_px or row0 + height > self.height_px:
            raise ValueError(
                f"roi {roi} is outside the {self.width_px} x {self.height_px} sensor; "
                "move the window inside the array"
            )
        if exposure_s < 0:
            raise ValueError(f"exposure_s must be >= 0, got {exposure_s}")
        spec = self.spec
        mean_e = signal + background_e + spec.dark_current_e_per_s * exposure_s
        mean_e = np.maximum(mean_e, 0.0)
        electrons = rng.poisson(mean_e).astype(np.float64) if spec.noise else mean_e
        electrons = np.minimum(electrons, spec.full_well_e)
        if spec.nonlinearity_per_e != 0.0:
            electrons = electrons + spec.nonlinearity_per_e * electrons**2
        electrons = electrons * self.prnu_gain((col0, row0, width, height))
        if spec.noise and spec.read_noise_e > 0.0:
            electrons = electrons + rng.normal(0.0, spec.read_noise_e, electrons.shape)
        adu = np.rint(electrons / spec.gain_e_per_adu + spec.bias_adu)
        return np.clip(adu, 0, spec.adc_max_adu).astype(np.uint16)
