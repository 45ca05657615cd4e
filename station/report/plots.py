"""Matplotlib figures of a report, rendered to PNG bytes with the Agg canvas (no pyplot state).

Image axes follow the station convention: x along columns to the right, y along rows downwards
(pixel centres at integers). Offsets, errors and displacements are in pixels.
"""

from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

DPI = 110


def to_png(fig: Figure) -> bytes:
    """PNG bytes of `fig`."""
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


def _radial_mean(r: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    index = np.digitize(r.ravel(), edges) - 1
    sums = np.bincount(index, values.ravel(), minlength=edges.size)[: edges.size - 1]
    counts = np.bincount(index, minlength=edges.size)[: edges.size - 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / counts


def epsf_spectrum(samples: np.ndarray, oversampling: int) -> tuple[np.ndarray, np.ndarray]:
    """Radially averaged |FFT| of the ePSF samples, normalised to 1 at zero frequency.

    Returns (frequency in cycles/px, amplitude). Sample spacing is 1/oversampling px.
    """
    amplitude = np.abs(np.fft.fft2(samples))
    amplitude /= amplitude[0, 0] if amplitude[0, 0] > 0 else 1.0
    fy = np.fft.fftfreq(samples.shape[0], d=1.0 / oversampling)
    fx = np.fft.fftfreq(samples.shape[1], d=1.0 / oversampling)
    f_radial = np.hypot(*np.meshgrid(fx, fy))
    step = oversampling / max(samples.shape)
    edges = np.arange(0.0, f_radial.max() + step, step)
    mean = _radial_mean(f_radial, amplitude, edges)
    centres = 0.5 * (edges[:-1] + edges[1:])
    keep = np.isfinite(mean)
    return centres[keep], mean[keep]


def epsf_figure(samples: np.ndarray, oversampling: int) -> Figure:
    """ePSF image, radial profile and spectrum with the grid's Nyquist limit (M/2 cycles/px)."""
    m = oversampling
    peak = float(samples.max()) if samples.max() > 0 else 1.0
    fig = Figure(figsize=(13, 4), layout="constrained")
    ax_img, ax_prof, ax_spec = fig.subplots(1, 3)
    n_rows, n_cols = samples.shape
    extent = (-0.5, n_cols / m - 0.5, n_rows / m - 0.5, -0.5)
    image = ax_img.imshow(samples / peak, extent=extent, cmap="viridis", origin="upper")
    ax_img.set(title=f"reference ePSF ({n_cols}x{n_rows} samples, M={m})", xlabel="x [px]")
    ax_img.set_ylabel("y [px]")
    fig.colorbar(image, ax=ax_img, label="relative intensity")

    total = float(samples.sum())
    rows, cols = np.indices(samples.shape)
    if total > 0:
        cy, cx = (rows * samples).sum() / total, (cols * samples).sum() / total
    else:
        cy, cx = (n_rows - 1) / 2, (n_cols - 1) / 2
    r_px = np.hypot(rows - cy, cols - cx) / m
    ax_prof.plot(r_px.ravel(), samples.ravel() / peak, ".", ms=4, alpha=0.5, label="samples")
    edges = np.arange(0.0, r_px.max() + 1.0 / m, 1.0 / m)
    mean = _radial_mean(r_px, samples / peak, edges)
    centres = 0.5 * (edges[:-1] + edges[1:])
    keep = np.isfinite(mean)
    ax_prof.plot(centres[keep], mean[keep], "-", color="C1", label="radial mean (1/M px bins)")
    ax_prof.set(title="radial profile about the CoG", xlabel="radius [px]")
    ax_prof.set_ylabel("relative intensity")
    ax_prof.legend()
    ax_prof.grid(alpha=0.3)

    freq, amplitude = epsf_spectrum(samples, m)
    shown = amplitude > 1e-12  # below that is rounding noise of the FFT
    ax_spec.semilogy(freq[shown], amplitude[shown], "-", color="C2")
    ax_spec.axvline(m / 2, color="C3", ls="--", label=f"grid Nyquist M/2 = {m / 2:g} cycles/px")
    ax_spec.axvline(0.5, color="0.5", ls=":", label="detector Nyquist 0.5 cycles/px")
    ax_spec.set(title="spectrum (radial mean of |FFT|)", xlabel="spatial frequency [cycles/px]")
    ax_spec.set_ylabel("relative amplitude")
    ax_spec.legend(fontsize="small")
    ax_spec.grid(alpha=0.3, which="both")
    return fig


def fit_residual_figure(residual_sigma: np.ndarray, oversampling: int, title: str) -> Figure:
    """Map of a reference fit's residual (data - model) in units of the noise sigma."""
    m = oversampling
    n_rows, n_cols = residual_sigma.shape
    extent = (-0.5, n_cols / m - 0.5, n_rows / m - 0.5, -0.5)
    finite = residual_sigma[np.isfinite(residual_sigma)]
    limit = float(np.max(np.abs(finite))) if finite.size and np.any(finite) else 1.0
    fig = Figure(figsize=(5.5, 4.4), layout="constrained")
    ax = fig.subplots()
    image = ax.imshow(residual_sigma, extent=extent, cmap="RdBu_r", vmin=-limit, vmax=limit)
    ax.set(title=title, xlabel="x [px]", ylabel="y [px]")
    fig.colorbar(image, ax=ax, label="(data - model) / noise sigma")
    return fig


def _binned(offset: np.ndarray, error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean error at each distinct offset (a 2-D scan repeats each x for every y)."""
    keys = np.round(offset, 6)
    unique, inverse = np.unique(keys, return_inverse=True)
    mean = np.bincount(inverse, error) / np.bincount(inverse)
    return unique, mean


def scurve_figure(
    true_offset_px: np.ndarray, errors_px: dict[str, np.ndarray], title: str = "S-curves"
) -> Figure:
    """Centroid error vs offset of the spot, x and y, one line per algorithm."""
    fig = Figure(figsize=(12, 4.4), layout="constrained")
    fig.suptitle(title)
    axes = fig.subplots(1, 2, sharey=True)
    for axis, (ax, label) in enumerate(zip(axes, ("x", "y"))):
        for index, (name, error) in enumerate(errors_px.items()):
            ok = np.isfinite(error[:, axis]) & np.isfinite(true_offset_px[:, axis])
            offset, mean = _binned(true_offset_px[ok, axis], error[ok, axis])
            ax.plot(offset, mean, "o-", ms=3, color=f"C{index % 10}", label=name)
        ax.axhline(0.0, color="0.4", lw=0.8)
        ax.set(title=f"{label}", xlabel=f"spot offset {label} [px]")
        ax.set_ylabel(f"centroid error {label} [px]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    return fig


def _image_axes(ax, title: str) -> None:
    ax.set(title=title, xlabel="x [px]", ylabel="y [px]", aspect="equal")
    if not ax.yaxis_inverted():
        ax.invert_yaxis()


def _magnitude_map(fig: Figure, ax, xy_px: np.ndarray, magnitude_px: np.ndarray, title: str):
    try:
        mappable = ax.tricontourf(xy_px[:, 0], xy_px[:, 1], magnitude_px, levels=20, cmap="magma")
    except (ValueError, RuntimeError):
        mappable = ax.scatter(xy_px[:, 0], xy_px[:, 1], c=magnitude_px, cmap="magma", s=12)
    ax.plot(xy_px[:, 0], xy_px[:, 1], ".", color="w", ms=1.5, alpha=0.6)
    fig.colorbar(mappable, ax=ax, label="magnitude [px]")
    _image_axes(ax, title)


def _quiver(ax, xy_px: np.ndarray, vectors_px: np.ndarray, title: str) -> None:
    magnitude = np.hypot(vectors_px[:, 0], vectors_px[:, 1])
    span = float(np.ptp(xy_px, axis=0).max()) or 1.0
    longest = float(magnitude.max()) if magnitude.size and magnitude.max() > 0 else 1.0
    scale = longest / (0.08 * span)  # longest arrow is 8 % of the field
    # Vectors are in image coordinates (y down); the y axis is inverted, so draw them as data.
    arrows = ax.quiver(
        xy_px[:, 0],
        xy_px[:, 1],
        vectors_px[:, 0],
        vectors_px[:, 1],
        magnitude,
        angles="xy",
        scale_units="xy",
        scale=scale,
        cmap="viridis",
        width=0.003,
    )
    ax.quiverkey(arrows, 0.80, 1.03, longest, f"{longest:.3g} px", labelpos="E", coordinates="axes")
    _image_axes(ax, "")
    ax.set_title(title, loc="left")


def distortion_figure(pixels_px: np.ndarray, displacement_px: np.ndarray) -> Figure:
    """Distortion vectors (measured - pinhole) as a vector field and as a magnitude map."""
    fig = Figure(figsize=(13, 5.5), layout="constrained")
    ax_vec, ax_mag = fig.subplots(1, 2)
    _quiver(ax_vec, pixels_px, displacement_px, f"distortion vectors ({len(pixels_px)} points)")
    magnitude = np.hypot(displacement_px[:, 0], displacement_px[:, 1])
    _magnitude_map(
        fig, ax_mag, pixels_px, magnitude, f"distortion magnitude (max {magnitude.max():.3g} px)"
    )
    return fig


def residuals_figure(pixels_px: np.ndarray, residuals_px: dict[str, np.ndarray]) -> Figure:
    """Residual vectors of each camera model (one column per model), RMS in the titles."""
    n = len(residuals_px)
    fig = Figure(figsize=(4.6 * n + 0.5, 4.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, n))
    for ax, (name, residual) in zip(axes, residuals_px.items()):
        rms = float(np.sqrt(np.mean(residual**2)))  # per axis, as in the results
        _quiver(ax, pixels_px, residual, f"{name}: RMS per axis {rms:.3g} px")
    return fig
