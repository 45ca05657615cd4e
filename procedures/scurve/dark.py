"""The random error's line for the run's own dark: what the mean dark leaves in every
dark-subtracted frame (`DarkResidual`), and the random error's spread when the scan is
centroided again with fresh draws of it (`dark_random_spread`, a parametric bootstrap)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from station.analysis.scurve import pooled_random_px

# Re-centroidings of the scan, each with a fresh draw of the dark's residual: the random error's
# "dark frames' noise" line (`dark_random_spread`), 7 degrees of freedom.
DARK_REPEATS = 8


@dataclass(frozen=True)
class DarkResidual:
    """What the mean dark leaves in every dark-subtracted frame: a pattern fixed per pixel, of
    standard deviation `sd_adu` (the dark frames' per-pixel scatter over sqrt(frames)), over the
    dark's footprint (top-left sensor pixel `col0`, `row0`; `shape` rows x cols)."""

    sd_adu: float
    col0: int
    row0: int
    shape: tuple[int, int]

    @classmethod
    def of(cls, dark) -> DarkResidual | None:
        """The residual of the dark step `dark`; None with fewer than two dark frames (no
        scatter to draw from) or a noise-free dark."""
        frames = np.asarray(dark.frames, dtype=float)
        if len(frames) < 2:
            return None
        sd = math.sqrt(float(np.mean(np.var(frames, axis=0, ddof=1))) / len(frames))
        if not sd > 0:
            return None
        return cls(sd, dark.roi.col0, dark.roi.row0, frames.shape[1:])


def dark_random_spread(centroider, data) -> dict[str, float | None]:
    """Standard deviation (px) of the single-frame random error over `DARK_REPEATS`
    re-centroidings of the scan, each with a fresh dark residual drawn from `ScanData.dark` (a
    parametric bootstrap): the part of the random error that the run's own dark puts in. It is
    common to every frame of a position, so the frames' scatter cannot show it; a fit that is
    fragile where the spot is undersampled (gauss, near a pixel edge) feels it (docs/study.md).

    Parameters
    ----------
    centroider : Centroider
        The algorithm, called on ``[n, h, w]`` windows with their sensor origins.
    data : ScanData
        The scan's dark-subtracted windows, their origins and the dark's residual.

    Returns
    -------
    dict
        ``random_dark_sd_x_px``, ``random_dark_sd_y_px`` (None without a dark residual or
        without repeated frames) and ``random_dark_repeats`` (None likewise).
    """
    out: dict[str, float | None] = dict.fromkeys(
        ("random_dark_sd_x_px", "random_dark_sd_y_px", "random_dark_repeats")
    )
    dark = data.dark
    if dark is None or data.n_frames < 2:
        return out
    h, w = data.windows.shape[1:]
    rows = (data.row0.astype(int) - dark.row0)[:, None, None] + np.arange(h)[None, :, None]
    cols = (data.col0.astype(int) - dark.col0)[:, None, None] + np.arange(w)[None, None, :]
    randoms = []
    for k in range(DARK_REPEATS):
        pattern = np.random.default_rng([k, 20260]).normal(0.0, dark.sd_adu, dark.shape)
        result = centroider(data.windows - pattern[rows, cols], data.col0, data.row0)
        xy = np.column_stack([result.x_px, result.y_px]).reshape(data.n_pos, data.n_frames, 2)
        randoms.append(pooled_random_px(xy))
    spread = np.std(randoms, axis=0, ddof=1)
    return {
        "random_dark_sd_x_px": float(spread[0]),
        "random_dark_sd_y_px": float(spread[1]),
        "random_dark_repeats": DARK_REPEATS,
    }
