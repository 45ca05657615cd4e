"""The pixel -> direction map as a tetra3rs camera model (focal length, crpix, distortion).

tetra3rs maps a pixel to its tangent plane as ``pixel - centre = crpix + distort(f_px * t)``,
with pixels about the image centre ``((W - 1) / 2, (H - 1) / 2)`` of the station's convention
(+x right, +y down), `t` the tangent-plane coordinates ``(xi, eta)`` of the direction in the
camera frame and the distortion acting about `crpix`. The station's sensor frame (eq. 1,
``w = [-(x - cx), -(y - cy), f]``) is that camera frame turned by half a turn about the
boresight, so ``t = (-s_x / s_z, -s_y / s_z)``.

Two distortion forms are fitted to the map's nodes inside the validity region, both linear in
their coefficients for a fixed focal length and crpix (the calibration's own):
- ``polynomial``: tetra3rs's SIP-like `PolynomialDistortion`, ``x_d = x + s sum A_pq (x/s)^p
  (y/s)^q`` (0 <= p + q <= order, s = W / 2), the forward (A, B) and inverse (AP, BP) terms
  fitted separately; coefficient k runs over degrees 0..order, p from the degree down to 0;
- ``radial``: `RadialDistortion` (k1, k2, k3 and p1, p2 in OpenCV's order:
  ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)``), pixels about crpix.
The one with the smaller forward RMS is the export; both residuals are stated. Units: px.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.errors import AnalysisError

POLYNOMIAL_ORDER = 4
ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0


def poly_terms(order: int) -> list[tuple[int, int]]:
    """(p, q) exponents in tetra3rs's coefficient order: degree 0..order, p from high to low.

    Parameters
    ----------
    order : int
        Highest total degree ``p + q``.

    Returns
    -------
    list of (int, int)
        The ``(order + 1) (order + 2) / 2`` exponent pairs ``(p, q)`` of ``x^p y^q``.
    """
    return [(p, d - p) for d in range(order + 1) for p in range(d, -1, -1)]


def _poly_design(xy: np.ndarray, scale: float, order: int) -> np.ndarray:
    u, v = xy[:, 0] / scale, xy[:, 1] / scale
    return np.column_stack([u**p * v**q for p, q in poly_terms(order)])


def _lstsq_scaled(design: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least squares with column scaling; refuses a rank-deficient design."""
    norms = np.linalg.norm(design, axis=0)
    norms[norms == 0] = 1.0
    scaled = design / norms
    sv = np.linalg.svd(scaled, compute_uv=False)
    if sv[-1] < 1e-10 * sv[0]:
        raise AnalysisError(
            "the direction map's nodes do not determine the tetra3rs distortion terms; "
            "calibrate over a larger part of the array"
        )
    coeffs, *_ = np.linalg.lstsq(scaled, target, rcond=None)
    return coeffs / norms[:, None] if coeffs.ndim == 2 else coeffs / norms


def radial_distort(xy: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """tetra3rs `RadialDistortion` forward, pixels about its centre; coeffs (k1, k2, k3, p1, p2).

    Parameters
    ----------
    xy : array [n, 2]
        Undistorted points (px) about the distortion centre.
    coeffs : array [5]
        ``(k1, k2, k3, p1, p2)`` in px units (k1 px^-2, k2 px^-4, k3 px^-6, p1 and p2 px^-1).

    Returns
    -------
    array [n, 2]
        Distorted points (px) about the same centre.
    """
    k1, k2, k3, p1, p2 = coeffs
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    return np.column_stack(
        [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
         y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y]
    )  # fmt: skip


def _radial_design(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Design [2n, 5] of x_d - x, y_d - y (stacked x then y) in (k1, k2, k3, p1, p2)."""
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    dx = np.column_stack([x * r2, x * r2**2, x * r2**3, 2 * x * y, r2 + 2 * x * x])
    dy = np.column_stack([y * r2, y * r2**2, y * r2**3, r2 + 2 * y * y, 2 * x * y])
    return dx, dy


def poly_apply(xy: np.ndarray, a: np.ndarray, b: np.ndarray, scale: float, order: int):
    """``xy + s * (design @ a, design @ b)``: tetra3rs's polynomial step (px).

    Parameters
    ----------
    xy : array [n, 2]
        Points (px) about crpix.
    a, b : array [k]
        Coefficients of x and y in `poly_terms` order (dimensionless).
    scale : float
        The normalisation s (px, W / 2).
    order : int
        Highest total degree.

    Returns
    -------
    array [n, 2]
        The mapped points (px).
    """
    design = _poly_design(xy, scale, order)
    return xy + scale * np.column_stack([design @ a, design @ b])


@dataclass
class Tetra3Export:
    """A tetra3rs camera model fitted to the direction map. Pixels about the image centre.

    `distortion` is ``{"model": "polynomial", "order", "scale", "a", "b", "ap", "bp"}`` or
    ``{"model": "radial", "k1", "k2", "k3", "p1", "p2"}``; `fit` holds both candidates'
    forward residuals (px) and inverse residuals (arcsec) over the validity-region nodes.
    """

    focal_length_px: float
    crpix: list[float]
    image_width: int
    image_height: int
    distortion: dict[str, Any]
    fit: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form, with the frame convention spelled out.

        Returns
        -------
        dict
            ``focal_length_px``, ``crpix`` [2] (px), ``image_width``, ``image_height`` (px),
            ``distortion``, ``fit`` and ``frame`` (text).
        """
        return {
            "focal_length_px": self.focal_length_px,
            "crpix": list(self.crpix),
            "image_width": self.image_width,
            "image_height": self.image_height,
            "distortion": self.distortion,
            "fit": self.fit,
            "frame": "tetra3rs camera frame: pixels about the image centre ((W-1)/2, (H-1)/2), "
            "+x right, +y down; tangent plane xi = -s_x/s_z, eta = -s_y/s_z of the station's "
            "sensor-frame direction s (half a turn about the boresight)",
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Tetra3Export:
        """The export a `to_dict` wrote.

        Parameters
        ----------
        data : dict
            The `to_dict` fields (``fit`` may be absent; ``frame`` is not read).

        Returns
        -------
        Tetra3Export
            The export.
        """
        return cls(
            float(data["focal_length_px"]),
            [float(v) for v in data["crpix"]],
            int(data["image_width"]),
            int(data["image_height"]),
            dict(data["distortion"]),
            dict(data.get("fit", {})),
        )

    def project_px(self, directions: np.ndarray) -> np.ndarray:
        """Pixels [n, 2] (station convention, full-array) of sensor-frame directions [n, 3].

        Parameters
        ----------
        directions : array [n, 3]
            Directions in the station's sensor frame (``s_z > 0``).

        Returns
        -------
        array [n, 2]
            Pixels ``(x, y)`` in px, pixel centres at integers, origin at pixel [0, 0].
        """
        d = np.atleast_2d(np.asarray(directions, dtype=float))
        ideal = self.focal_length_px * np.column_stack([-d[:, 0] / d[:, 2], -d[:, 1] / d[:, 2]])
        dist = self.distortion
        if dist["model"] == "polynomial":
            a, b = np.asarray(dist["a"]), np.asarray(dist["b"])
            distorted = poly_apply(ideal, a, b, dist["scale"], dist["order"])
        else:
            distorted = radial_distort(
                ideal, np.array([dist[k] for k in ("k1", "k2", "k3", "p1", "p2")])
            )
        centre = np.array([(self.image_width - 1) / 2.0, (self.image_height - 1) / 2.0])
        return centre + np.asarray(self.crpix) + distorted


def _fit_polynomial(ideal: np.ndarray, distorted: np.ndarray, scale: float):
    """tetra3rs polynomial terms (forward A, B; inverse AP, BP) and both residuals [n, 2] px."""
    design = _poly_design(ideal, scale, POLYNOMIAL_ORDER)
    fwd = _lstsq_scaled(design, (distorted - ideal) / scale)
    inverse_design = _poly_design(distorted, scale, POLYNOMIAL_ORDER)
    inv = _lstsq_scaled(inverse_design, (ideal - distorted) / scale)
    polynomial = {
        "model": "polynomial",
        "order": POLYNOMIAL_ORDER,
        "scale": scale,
        "a": fwd[:, 0].tolist(),
        "b": fwd[:, 1].tolist(),
        "ap": inv[:, 0].tolist(),
        "bp": inv[:, 1].tolist(),
    }
    poly_fwd = poly_apply(ideal, fwd[:, 0], fwd[:, 1], scale, POLYNOMIAL_ORDER) - distorted
    poly_inv = poly_apply(distorted, inv[:, 0], inv[:, 1], scale, POLYNOMIAL_ORDER) - ideal
    return polynomial, poly_fwd, poly_inv


def _fit_radial(ideal: np.ndarray, distorted: np.ndarray) -> np.ndarray:
    """tetra3rs radial coefficients (k1, k2, k3, p1, p2), pixels about crpix."""
    dx, dy = _radial_design(ideal)
    return _lstsq_scaled(np.vstack([dx, dy]), np.concatenate((distorted - ideal).T))


def fit_tetra3_model(
    x_px: np.ndarray,
    y_px: np.ndarray,
    directions: np.ndarray,
    *,
    focal_px: float,
    principal_point_px: np.ndarray,
    width_px: int,
    height_px: int,
    region_px: dict[str, list[float]] | None = None,
) -> Tetra3Export:
    """Fit the tetra3rs camera model to a direction grid ``directions[j, i]`` at
    ``(x_px[i], y_px[j])`` (sensor frame), over the nodes inside `region_px` ({"x": [lo, hi],
    "y": [lo, hi]}, the calibration's validity region; None: all nodes).

    Parameters
    ----------
    x_px, y_px : (nx,), (ny,) grid node coordinates, px.
    directions : (ny, nx, 3) unit directions, sensor frame.
    focal_px : focal length in px (focal_mm / pitch_mm), kept fixed.
    principal_point_px : (2,) principal point, px (crpix = it minus the image centre).

    Returns
    -------
    Tetra3Export with the better of the two forms and both residuals in `fit`.
    """
    gx, gy = np.meshgrid(np.asarray(x_px, float), np.asarray(y_px, float))
    pixels = np.column_stack([gx.ravel(), gy.ravel()])
    d = np.asarray(directions, float).reshape(-1, 3)
    if region_px is not None:
        (x0, x1), (y0, y1) = region_px["x"], region_px["y"]
        inside = (
            (pixels[:, 0] >= x0)
            & (pixels[:, 0] <= x1)
            & (pixels[:, 1] >= y0)
            & (pixels[:, 1] <= y1)
        )
        pixels, d = pixels[inside], d[inside]
    if len(pixels) < 20:
        raise AnalysisError(
            f"only {len(pixels)} direction-map nodes lie in the validity region; the tetra3rs "
            "export needs at least 20 (calibrate over a larger part of the array)"
        )
    centre = np.array([(width_px - 1) / 2.0, (height_px - 1) / 2.0])
    crpix = np.asarray(principal_point_px, float) - centre
    ideal = focal_px * np.column_stack([-d[:, 0] / d[:, 2], -d[:, 1] / d[:, 2]])
    distorted = pixels - centre - crpix
    scale = width_px / 2.0

    polynomial, poly_fwd, poly_inv = _fit_polynomial(ideal, distorted, scale)
    rad = _fit_radial(ideal, distorted)
    radial = {"model": "radial", **dict(zip(("k1", "k2", "k3", "p1", "p2"), map(float, rad)))}
    rad_fwd = radial_distort(ideal, rad) - distorted

    def stats(err_px: np.ndarray) -> dict[str, float]:
        norm = np.linalg.norm(err_px, axis=1)
        return {"rms_px": float(np.sqrt(np.mean(norm**2))), "max_px": float(norm.max())}

    fit = {
        "nodes": len(pixels),
        "polynomial_forward": stats(poly_fwd),
        # the AP/BP terms alone; tetra3rs's pixel -> tangent plane refines them by iteration
        # and equals the forward model's exact inverse
        "polynomial_inverse_terms_arcsec_rms": float(
            np.sqrt(np.mean(np.sum(poly_inv**2, axis=1))) / focal_px * ARCSEC_PER_RAD
        ),
        "radial_forward": stats(rad_fwd),
        "region_px": region_px,
    }
    best = polynomial if stats(poly_fwd)["rms_px"] <= stats(rad_fwd)["rms_px"] else radial
    fit["chosen"] = best["model"]
    return Tetra3Export(float(focal_px), crpix.tolist(), int(width_px), int(height_px), best, fit)
