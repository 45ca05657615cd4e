"""Star windows: find the star in a frame and cut centroid windows around it.

Frames are `[row, col]` arrays of a readout region whose top-left pixel sits at sensor
position `(col0, row0)`; returned window offsets are sensor positions of window pixel
`[0, 0]`, so centroids come out in sensor pixels (pixel centres at integers).
"""

from __future__ import annotations

import numpy as np

from station.errors import AnalysisError, SaturatedFrame, StarNotFound


def brightest_pixel(frame: np.ndarray, smooth: bool = True) -> tuple[int, int]:
    """(col, row) of the brightest pixel, after a 3 x 3 box sum if `smooth` (hot pixels).

    Parameters
    ----------
    frame : array [rows, cols]
        A frame (ADU).
    smooth : bool
        Take the maximum of the 3 x 3 box sum (edge pixels repeated) instead of single pixels.

    Returns
    -------
    (int, int)
        ``(col, row)`` of that pixel in frame coordinates.
    """
    image = np.asarray(frame, dtype=float)
    if smooth and min(image.shape) >= 3:
        padded = np.pad(image, 1, mode="edge")
        image = sum(
            padded[1 + dr : 1 + dr + frame.shape[0], 1 + dc : 1 + dc + frame.shape[1]]
            for dr in (-1, 0, 1)
            for dc in (-1, 0, 1)
        )
    row, col = np.unravel_index(int(np.argmax(image)), image.shape)
    return int(col), int(row)


def locate_star(
    frame: np.ndarray, background_adu: float | None = None, min_snr: float = 5.0
) -> tuple[int, int]:
    """(col, row) of the star in `frame`; `StarNotFound` if nothing stands out of the noise.

    Parameters
    ----------
    frame : array [rows, cols]
        A frame (ADU).
    background_adu : float or None
        Background level (ADU); None: the frame's median.
    min_snr : float
        How far (in units of the 1.4826 MAD noise, at least 1 ADU) the star must stand out.

    Returns
    -------
    (int, int)
        ``(col, row)`` of the brightest (3 x 3 smoothed) pixel in frame coordinates.

    Raises
    ------
    StarNotFound
        Nothing stands `min_snr` above the background.
    """
    image = np.asarray(frame, dtype=float)
    if background_adu is None:
        background_adu = float(np.median(image))
    noise = 1.4826 * float(np.median(np.abs(image - np.median(image)))) + 1e-9
    col, row = brightest_pixel(image)
    if image[row, col] - background_adu < min_snr * max(noise, 1.0):
        raise StarNotFound(
            f"no star found: brightest pixel ({col}, {row}) is {image[row, col]:.0f} ADU over a "
            f"background of {background_adu:.0f} ADU; open the shutter, check the lamp and the "
            "exposure, or point the stage at the star"
        )
    return col, row


def cut_windows(
    frames: np.ndarray,
    col0: int,
    row0: int,
    size_px: int,
    centres: np.ndarray | None = None,
    saturation_adu: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut `size_px` x `size_px` windows from `frames [n, rows, cols]`.

    Each window is centred on that frame's brightest pixel (as a star sensor does), or on
    `centres` if given.

    Parameters
    ----------
    frames : array [n, rows, cols] or [rows, cols]
        Frames of a readout window (ADU).
    col0, row0 : int
        Sensor position (px) of the frames' pixel ``[0, 0]``.
    size_px : int
        Window side (px; odd sizes centre exactly).
    centres : array [n, 2] or None
        ``(col, row)`` per frame in frame coordinates; None: each frame's brightest pixel.
    saturation_adu : float or None
        Refuse windows that reach this value (ADU); None: no check.

    Returns
    -------
    windows : array [n, size_px, size_px]
        The windows (float64, ADU).
    col0, row0 : array [n]
        Sensor position (px) of each window's pixel ``[0, 0]``.

    Raises
    ------
    StarNotFound
        A window would leave the frame.
    SaturatedFrame
        A window reaches `saturation_adu`.
    """
    frames = np.asarray(frames)
    if frames.ndim == 2:
        frames = frames[None]
    n, rows, cols = frames.shape
    half = size_px // 2
    windows = np.empty((n, size_px, size_px))
    offsets_c = np.empty(n, dtype=int)
    offsets_r = np.empty(n, dtype=int)
    for k in range(n):
        if centres is None:
            c, r = brightest_pixel(frames[k])
        else:
            c, r = (int(v) for v in centres[k])
        c_lo, r_lo = c - half, r - half
        if c_lo < 0 or r_lo < 0 or c_lo + size_px > cols or r_lo + size_px > rows:
            raise StarNotFound(
                f"the star at ({col0 + c}, {row0 + r}) is too close to the edge of the "
                f"{cols} x {rows} readout window for a {size_px} px centroid window; "
                "centre the readout window on the star or use a larger one"
            )
        window = frames[k, r_lo : r_lo + size_px, c_lo : c_lo + size_px]
        if saturation_adu is not None and window.max() >= saturation_adu:
            raise SaturatedFrame(
                f"frame {k}: star window at ({col0 + c}, {row0 + r}) reaches "
                f"{window.max():.0f} ADU (saturation {saturation_adu:.0f}); "
                "lower the collimator intensity or the exposure"
            )
        windows[k] = window
        offsets_c[k] = col0 + c_lo
        offsets_r[k] = row0 + r_lo
    return windows, offsets_c, offsets_r


def dark_over(dark_frame: np.ndarray, dark_col0: int, dark_row0: int, roi) -> np.ndarray:
    """The part of a mean dark frame (ADU, top-left pixel at sensor `(dark_col0, dark_row0)`)
    that covers the readout window `roi` (`col0, row0, width, height`); `AnalysisError` if the
    dark does not cover it.

    Parameters
    ----------
    dark_frame : array [rows, cols]
        Mean dark frame (ADU, bias included).
    dark_col0, dark_row0 : int
        Sensor position (px) of its pixel ``[0, 0]``.
    roi : readout window
        ``col0``, ``row0``, ``width``, ``height`` in sensor px.

    Returns
    -------
    array [roi.height, roi.width]
        The dark over the readout window (ADU, a view of `dark_frame`).
    """
    dark = np.asarray(dark_frame, dtype=float)
    c, r = roi.col0 - dark_col0, roi.row0 - dark_row0
    if c < 0 or r < 0 or c + roi.width > dark.shape[1] or r + roi.height > dark.shape[0]:
        raise AnalysisError(
            f"the dark ({dark.shape[1]} x {dark.shape[0]} px at {dark_col0}, {dark_row0}) does "
            f"not cover the readout window {roi.width} x {roi.height} px at {roi.col0}, "
            f"{roi.row0}; take the dark with the same (or a larger) readout window"
        )
    return dark[r : r + roi.height, c : c + roi.width]


def cut_position_windows(
    frames: np.ndarray, col0: int, row0: int, size_px: int, dark: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dark-subtracted windows of all frames `[n, rows, cols]` taken at one spot position.

    Placement rule: one window for the position, centred on the brightest pixel (3 x 3 box
    sum) of the position's dark-subtracted mean frame, the same for every frame, so the window
    cannot flip between neighbouring pixels from frame to frame at a half-pixel position.

    Parameters
    ----------
    frames : array [n, rows, cols] or [rows, cols]
        Frames of a readout window at one position (ADU).
    col0, row0 : int
        Sensor position (px) of the frames' pixel ``[0, 0]``.
    size_px : int
        Window side (px).
    dark : array [rows, cols] or None
        Mean dark frame of the same readout window (ADU, bias included); None: frames used as
        they are.

    Returns
    -------
    windows : array [n, size_px, size_px]
        Dark-subtracted windows (float64, ADU).
    col0, row0 : array [n]
        Sensor position (px) of each window's pixel ``[0, 0]`` (all the same).
    raw_max_adu : array [n]
        The brightest raw pixel of each window before the dark is subtracted (for the
        saturation check).

    Raises
    ------
    StarNotFound
        The window would leave the frame.
    """
    frames = np.asarray(frames)
    if frames.ndim == 2:
        frames = frames[None]
    dark = np.zeros(frames.shape[1:]) if dark is None else np.asarray(dark, dtype=float)
    centre = brightest_pixel(frames.astype(float).mean(axis=0) - dark)
    centres = np.tile(centre, (len(frames), 1))
    raw, offsets_c, offsets_r = cut_windows(frames, col0, row0, size_px, centres=centres)
    dark_window = cut_windows(dark[None], col0, row0, size_px, centres=centres[:1])[0][0]
    return raw - dark_window, offsets_c, offsets_r, raw.max(axis=(1, 2))


def quick_centroid(frame: np.ndarray, size_px: int = 5) -> tuple[float, float] | None:
    """Rough star position (x, y) in frame coordinates for live displays: centre of gravity of a
    `size_px` window on the brightest pixel, median background removed. None if no star fits.

    Parameters
    ----------
    frame : array [rows, cols]
        A frame (ADU).
    size_px : int
        Window side (px, odd).

    Returns
    -------
    (float, float) or None
        ``(x, y)`` in frame px (pixel centres at integers); None when the window would leave the
        frame or holds no signal above the median.
    """
    image = np.asarray(frame, dtype=float)
    col, row = brightest_pixel(image)
    half = size_px // 2
    if not (half <= col < image.shape[1] - half and half <= row < image.shape[0] - half):
        return None
    window = image[row - half : row + half + 1, col - half : col + half + 1] - np.median(image)
    window = np.clip(window, 0.0, None)
    total = window.sum()
    if not total > 0:
        return None
    offsets = np.arange(-half, half + 1)
    return (
        col + float((window.sum(axis=0) * offsets).sum() / total),
        row + float((window.sum(axis=1) * offsets).sum() / total),
    )
