"""Star detection and windows on one dark-subtracted sky frame (pixels: station convention).

A star is a connected group of pixels whose 3 x 3 box mean stands `threshold_sigma` noise
sigmas above the background (the frame's median; sigma from the median absolute deviation,
reduced by 3 for the box). Each star gets one `window_px` window centred on its brightest box
pixel. Stars whose windows leave the frame or overlap another star's window are left out
(counted), saturated windows are left out of the fits (counted).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class Detections:
    """Windows of one frame, brightest first.

    `windows` [n, w, w] ADU (dark subtracted; the sky background is kept, so that the noise
    model sees its photon noise and the centroider fits it), `col0`/`row0` [n] sensor offsets
    of window pixel [0, 0], `peak_xy` [n, 2] the brightest box pixel, `flux_adu` [n] the
    window sum above the background,
    `saturated` [n] whether the raw window reaches saturation; `edge`, `blended`: stars left
    out (window off the frame, windows overlapping); `noise_adu`: the frame's pixel noise.
    """

    windows: np.ndarray
    col0: np.ndarray
    row0: np.ndarray
    peak_xy: np.ndarray
    flux_adu: np.ndarray
    saturated: np.ndarray
    edge: int
    blended: int
    noise_adu: float


def detect_stars(
    raw: np.ndarray,
    dark: np.ndarray,
    window_px: int,
    saturation_adu: float,
    threshold_sigma: float = 5.0,
    max_stars: int = 400,
) -> Detections:
    """Detect stars in `raw` [rows, cols] (ADU) minus `dark` (the median dark, ADU)."""
    dark_free = raw.astype(np.float32)
    dark_free -= dark
    sample = dark_free[::4, ::4]
    background = float(np.median(sample))
    noise = 1.4826 * float(np.median(np.abs(sample - background))) + 1e-6
    box = cv2.blur(dark_free, (3, 3), borderType=cv2.BORDER_REPLICATE)  # 3 x 3 box mean
    box -= background
    mask = box > threshold_sigma * noise / 3.0
    labels, count = ndimage.label(mask)
    rows, cols = dark_free.shape
    half = window_px // 2
    if count == 0:
        empty = np.zeros((0, window_px, window_px))
        z = np.zeros(0, dtype=int)
        return Detections(
            empty, z, z, np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool), 0, 0, noise
        )
    # blob sums over the mask's pixels only (memory: a few full-frame arrays, not per label)
    members = labels[mask]
    sums = np.bincount(members, weights=box[mask], minlength=count + 1)[1:]
    del members
    order = np.argsort(-sums)[:max_stars]
    slices = ndimage.find_objects(labels)
    peak_rc = np.empty((len(order), 2), dtype=int)
    for n, k in enumerate(order):
        sl = slices[k]
        blob = np.where(labels[sl] == k + 1, box[sl], -np.inf)
        r, c = np.unravel_index(int(np.argmax(blob)), blob.shape)
        peak_rc[n] = (sl[0].start + r, sl[1].start + c)
    del labels, mask, box
    inside = (
        (peak_rc[:, 0] - half >= 0)
        & (peak_rc[:, 1] - half >= 0)
        & (peak_rc[:, 0] - half + window_px <= rows)
        & (peak_rc[:, 1] - half + window_px <= cols)
    )
    edge = int((~inside).sum())
    peak_rc = peak_rc[inside]
    # windows of two stars overlap: both are left out (a neighbour biases the centroid)
    if len(peak_rc) > 1:
        gap = np.abs(peak_rc[:, None, :] - peak_rc[None, :, :]).max(axis=2)
        np.fill_diagonal(gap, window_px)
        alone = gap.min(axis=1) >= window_px
    else:
        alone = np.ones(len(peak_rc), bool)
    blended = int((~alone).sum())
    peak_rc = peak_rc[alone]
    n = len(peak_rc)
    windows = np.empty((n, window_px, window_px))
    saturated = np.zeros(n, bool)
    for k, (r, c) in enumerate(peak_rc):
        r0, c0 = r - half, c - half
        windows[k] = dark_free[r0 : r0 + window_px, c0 : c0 + window_px]
        saturated[k] = raw[r0 : r0 + window_px, c0 : c0 + window_px].max() >= saturation_adu
    return Detections(
        windows,
        peak_rc[:, 1] - half,
        peak_rc[:, 0] - half,
        peak_rc[:, ::-1].astype(float),
        windows.reshape(n, -1).sum(axis=1) - background * window_px**2,
        saturated,
        edge,
        blended,
        noise,
    )
