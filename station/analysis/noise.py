"""Detector noise model estimated from the data (no datasheet needed).

Read noise and bias come from the dark (temporal scatter and mean of each pixel over the
dark frames); the conversion gain from the photon-transfer relation of the lit frames:
``var = read_var + (mean - bias) / gain`` fitted over pixels and steps.
Frames are ``uint16 [n, rows, cols]`` stacks of one position each.

The read variance is the median over pixels of each pixel's sample variance (robust to hot
pixels) divided by the median of chi2(n - 1) / (n - 1): the sample variance of n normal values
has that distribution, so its plain median is low (by 16 % for n = 5, 3.5 % for n = 20).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from station.analysis.centroid import NoiseModel


def median_variance(stack: np.ndarray) -> float:
    """Unbiased median estimate of a common per-pixel variance (ADU^2) from a stack
    ``[n, rows, cols]`` of n >= 2 frames (module docstring).

    Parameters
    ----------
    stack : array [n, rows, cols]
        Frames of the same scene (ADU), n >= 2.

    Returns
    -------
    float
        The variance (ADU^2): the median per-pixel sample variance over the median of
        ``chi2_{n-1} / (n - 1)``.
    """
    n = len(stack)
    per_pixel = np.asarray(stack, dtype=float).var(axis=0, ddof=1)
    return float(np.median(per_pixel) / (chi2.ppf(0.5, n - 1) / (n - 1)))


def estimate_noise_model(
    dark_frames: np.ndarray | None, lit_stacks: list[np.ndarray]
) -> NoiseModel:
    """Pixel noise model from a dark stack and stacks of lit frames.

    Parameters
    ----------
    dark_frames : array [f, h, w] or None
        Dark frames (ADU): bias and read noise; None or fewer than 2 frames: taken from the
        first lit stack.
    lit_stacks : list of arrays [f_k, h_k, w_k]
        Repeated frames of one scene each (ADU; stacks of fewer than 2 frames are skipped): the
        gain from their variance beyond the read noise on pixels well above it (1 when fewer
        than 10 such pixels).

    Returns
    -------
    NoiseModel
        Read noise (ADU), gain (e-/ADU), bias (ADU).
    """
    if dark_frames is not None and len(dark_frames) >= 2:
        dark = np.asarray(dark_frames, dtype=float)
        bias_adu = float(np.median(dark.mean(axis=0)))
        read_var = median_variance(dark)
    else:
        first = np.asarray(lit_stacks[0], dtype=float)
        bias_adu = float(np.median(first.mean(axis=0)))
        read_var = median_variance(first)
    means, variances = [], []
    for stack in lit_stacks:
        stack = np.asarray(stack, dtype=float)
        if len(stack) < 2:
            continue
        means.append(stack.mean(axis=0).ravel())
        variances.append(stack.var(axis=0, ddof=1).ravel())
    gain = 1.0
    if means:
        signal = np.concatenate(means) - bias_adu
        excess = np.concatenate(variances) - read_var
        lit = signal > 20 * np.sqrt(max(read_var, 1.0))
        if lit.sum() >= 10 and np.sum(excess[lit]) > 0:
            # least squares through the origin: excess = signal / gain
            gain = float(np.sum(signal[lit] ** 2) / np.sum(signal[lit] * excess[lit]))
    return NoiseModel(
        read_noise_adu=float(np.sqrt(max(read_var, 1e-12))), gain_e_per_adu=gain, bias_adu=bias_adu
    )


def noise_present_fraction(
    lit_stacks: list[np.ndarray], dark_stack: np.ndarray, noise: NoiseModel
) -> float:
    """Fraction of the modelled noise variance that dark-subtracted mean images carry: the
    measured variance of each mean (the frame-to-frame scatter of its ``[N, rows, cols]`` lit
    frames over N, plus that of the ``dark_stack`` over its count) summed over every pixel of
    every stack, over the same sum modelled by ``noise`` (ADU; signal = lit mean - dark mean).
    About 1 for frames with the modelled noise, 0 for noise-free simulated frames judged
    against a stated noise; 1 when a stack has a single frame (nothing to measure).

    Parameters
    ----------
    lit_stacks : list of array [N, rows, cols]
        Frames of each lit image (ADU), all of one window size.
    dark_stack : array [N_dark, rows, cols]
        Dark frames (ADU).
    noise : NoiseModel
        The modelled pixel noise (ADU).

    Returns
    -------
    float
        Measured over modelled variance (dimensionless).
    """
    dark = np.asarray(dark_stack, float)
    if dark.shape[0] < 2 or any(len(s) < 2 for s in lit_stacks):
        return 1.0
    dark_mean = dark.mean(axis=0)
    dark_var = dark.var(axis=0, ddof=1).sum() / len(dark)
    dark_model = noise.read_noise_adu**2 * dark_mean.size / len(dark)
    measured = modelled = 0.0
    for stack in lit_stacks:
        frames = np.asarray(stack, float)
        measured += frames.var(axis=0, ddof=1).sum() / len(frames) + dark_var
        signal = np.maximum(frames.mean(axis=0) - dark_mean, 0.0)
        modelled += noise.variance_adu2(signal).sum() / len(frames) + dark_model
    return float(measured / modelled)
