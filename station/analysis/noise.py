"""Detector noise model estimated from the data (no datasheet needed).

Read noise and bias come from the dark (temporal scatter and mean of each pixel over the
dark frames); the conversion gain from the photon-transfer relation of the lit frames:
``var = read_var + (mean - bias) / gain`` fitted over pixels and steps.
Frames are ``uint16 [n, rows, cols]`` stacks of one position each.
"""

from __future__ import annotations

import numpy as np

from station.analysis.centroid import NoiseModel


def estimate_noise_model(
    dark_frames: np.ndarray | None, lit_stacks: list[np.ndarray]
) -> NoiseModel:
    """NoiseModel (ADU) from a dark stack and stacks of lit frames (>= 2 frames each)."""
    if dark_frames is not None and len(dark_frames) >= 2:
        dark = np.asarray(dark_frames, dtype=float)
        bias_adu = float(np.median(dark.mean(axis=0)))
        read_var = float(np.median(dark.var(axis=0, ddof=1)))
    else:
        first = np.asarray(lit_stacks[0], dtype=float)
        bias_adu = float(np.median(first.mean(axis=0)))
        read_var = float(np.median(first.var(axis=0, ddof=1)))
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
