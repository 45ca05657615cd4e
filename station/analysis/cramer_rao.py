"""Cramer-Rao lower bound of a star's position in one window (Poisson + Gaussian read noise).

Pixel means in electrons: ``mu = flux_e * p(x, y) + background_e`` with ``p`` the unit-flux pixel
model. Fisher information over ``theta = (x, y, flux, background)`` (or ``(x, y)`` only):
``I_ab = sum_pixels d_a mu d_b mu / (mu + read_noise_e**2)`` (the read noise treated as a Poisson
offset of variance ``read_noise_e**2``, the usual approximation of the Poisson-Gaussian law).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from station.analysis.epsf import ReferenceEpsf
from station.analysis.epsf_resample import render
from station.analysis.linear_solve import require_invertible, solve_least_squares
from station.errors import AnalysisError


@dataclass(frozen=True)
class CramerRao:
    """Bounds (px) and the Fisher matrix over (x, y[, flux, background])."""

    sigma_x_px: float
    sigma_y_px: float
    fisher: np.ndarray


def epsf_pixel_model(
    reference: ReferenceEpsf, col0: float, row0: float, height: int, width: int
) -> Callable[[float, float], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Unit-flux pixel values of a window and their x, y derivatives from a reference ePSF,
    for a star whose CoG centroid is at ``(x, y)`` sensor px.

    Parameters
    ----------
    reference : ReferenceEpsf
        The reference ePSF (its CoG centroid is the star position's origin).
    col0, row0 : float
        Sensor position (px) of window pixel ``[0, 0]`` (pixel centres at integers).
    height, width : int
        Window size (px).

    Returns
    -------
    callable
        ``model(x, y) -> (p, dp_dx, dp_dy)``: arrays [height, width], the unit-flux pixel values
        (sum about 1 for a window that holds the star) and their derivatives (per px) at the CoG
        centroid ``(x, y)`` (sensor px).
    """
    table = reference.sampled()
    xs = (col0 + np.arange(width, dtype=float))[None]
    ys = (row0 + np.arange(height, dtype=float))[None]

    def model(x: float, y: float):
        sx = np.array([x - reference.centroid_x_px])
        sy = np.array([y - reference.centroid_y_px])
        p, px, py = render(table, xs, ys, sx, sy)
        return p[0], px[0], py[0]

    return model


def cramer_rao_position(
    model: Callable,
    x_px: float,
    y_px: float,
    flux_e: float,
    background_e: float,
    read_noise_e: float,
    free_flux_background: bool = True,
    step_px: float = 1e-3,
) -> CramerRao:
    """Cramer-Rao bound of ``(x, y)`` for a pixel model at a star position.

    Parameters
    ----------
    model : callable
        ``model(x, y)`` returns unit-flux expected pixel values ``p [h, w]`` (fraction of the
        star's electrons), or a tuple ``(p, dp/dx, dp/dy)``; without derivatives they are taken
        by central differences of `step_px`.
    x_px, y_px : float
        Star position (px).
    flux_e, background_e, read_noise_e : float
        Star flux, background per pixel and read noise (electrons).
    free_flux_background : bool
        Flux and background are nuisance parameters (False: known).
    step_px : float
        Difference step (px).

    Returns
    -------
    CramerRao
        Bounds sigma_x, sigma_y (px) and the Fisher matrix over (x, y[, flux, background]).
    """
    out = model(x_px, y_px)
    if isinstance(out, tuple):
        p, px, py = (np.asarray(a, float) for a in out)
    else:
        p = np.asarray(out, float)
        px = (np.asarray(model(x_px + step_px, y_px)) - model(x_px - step_px, y_px)) / (2 * step_px)
        py = (np.asarray(model(x_px, y_px + step_px)) - model(x_px, y_px - step_px)) / (2 * step_px)
    mu = flux_e * p + background_e
    var = np.maximum(mu, 0.0) + read_noise_e**2
    if not np.all(var > 0):
        raise AnalysisError("zero pixel variance: give a read noise or a background > 0.")
    derivs = [flux_e * px, flux_e * py]
    if free_flux_background:
        derivs += [p, np.ones_like(p)]
    d = np.stack([a.ravel() for a in derivs])
    fisher = (d / var.ravel()) @ d.T
    require_invertible(
        fisher,
        "the Fisher matrix of the star's position"
        + (", flux and background" if free_flux_background else ""),
        "the window holds no information on a parameter: centre the star and give it flux",
    )
    cov = np.linalg.inv(fisher)
    return CramerRao(float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1])), fisher)


def fit_flux_background(p: np.ndarray, window: np.ndarray) -> tuple[float, float]:
    """Least-squares ``(flux, background)`` of ``window ~ flux * p + background`` (same units as
    ``window``; ``p`` the unit-flux pixel model).

    Parameters
    ----------
    p : array [h, w]
        Unit-flux pixel model of the window.
    window : array [h, w]
        The window's pixel values (ADU or electrons).

    Returns
    -------
    (float, float)
        ``(flux, background)`` in the units of `window` (background per pixel).

    Raises
    ------
    AnalysisError
        The model is flat over the window, so flux and background are not separable.
    """
    p = np.asarray(p, float).ravel()
    design = np.column_stack([p, np.ones_like(p)])
    flux, background = solve_least_squares(
        design,
        np.asarray(window, float).ravel(),
        "the flux and background of a window",
        "the model is flat over the window: use a window that holds the star",
        ["flux", "background"],
    ).coef
    return float(flux), float(background)


def scan_bounds_px(
    reference: ReferenceEpsf,
    mean_windows_adu: np.ndarray,
    col0: np.ndarray,
    row0: np.ndarray,
    xy_px: np.ndarray,
    read_noise_adu: float,
    gain_e_per_adu: float,
) -> dict[str, np.ndarray]:
    """Single-frame CRB (px) of ``(x, y)`` at each scan position from a reference ePSF.

    Flux and background (ADU) are least-squares fitted to each mean window with the ePSF's pixel
    model, then the bound takes them, with flux and background free, in electrons.

    Parameters
    ----------
    reference : ReferenceEpsf
        The reference ePSF.
    mean_windows_adu : array [n, h, w]
        Mean dark-subtracted window per position (ADU).
    col0, row0 : arrays [n]
        Window origins (sensor px).
    xy_px : array [n, 2]
        The star's measured position (sensor px).
    read_noise_adu, gain_e_per_adu : float
        Read noise (ADU) and gain (e-/ADU).

    Returns
    -------
    dict
        ``sigma_px [n, 2]``, ``flux_adu [n]``, ``background_adu [n]``; NaN where the position
        is not finite.
    """
    n, height, width = mean_windows_adu.shape
    sigma = np.full((n, 2), np.nan)
    flux, background = np.full(n, np.nan), np.full(n, np.nan)
    for k in range(n):
        if not np.all(np.isfinite(xy_px[k])):
            continue
        model = epsf_pixel_model(reference, float(col0[k]), float(row0[k]), height, width)
        p = model(*xy_px[k])[0]
        flux[k], background[k] = fit_flux_background(p, mean_windows_adu[k])
        bound = cramer_rao_position(
            model,
            *xy_px[k],
            flux_e=flux[k] * gain_e_per_adu,
            background_e=background[k] * gain_e_per_adu,
            read_noise_e=read_noise_adu * gain_e_per_adu,
        )
        sigma[k] = bound.sigma_x_px, bound.sigma_y_px
    return {"sigma_px": sigma, "flux_adu": flux, "background_adu": background}


def pooled_bound_px(sigma_px: np.ndarray) -> np.ndarray:
    """The bound of a scatter pooled over positions (`station.analysis.scurve.error_stats`:
    sqrt of the mean per-position variance): sqrt of the mean of the per-position bounds squared
    (px, per axis), NaN positions left out.

    Parameters
    ----------
    sigma_px : array [m, 2]
        Per-position bounds ``(sigma_x, sigma_y)`` (px); nan where a position has none.

    Returns
    -------
    array [2]
        The pooled bound per axis (px); nan for an axis with no finite position.
    """
    return np.sqrt(np.nanmean(np.asarray(sigma_px, float) ** 2, axis=0))
