"""The tetra3rs export of a direction map: evaluated by tetra3rs itself, its projection agrees
with the map within the residual the export states, both distortion forms."""

from __future__ import annotations

import numpy as np
import pytest

from procedures.sky.calibration import tetra3_camera
from station.analysis.tetra3_export import Tetra3Export, fit_tetra3_model, poly_terms

WIDTH, HEIGHT, FOCAL_PX, PITCH_MM = 640, 480, 1400.0, 0.0066
PP_PX = np.array([(WIDTH - 1) / 2 + 3.2, (HEIGHT - 1) / 2 - 1.7])


def _brown_grid(k1, k2, p1, n=25):
    """A direction grid of a Brown lens (He eq. 8, mm about the principal point): pixels of a
    grid of ideal points, and their sensor-frame directions (eq. 1)."""
    xs, ys = np.linspace(0, WIDTH - 1, n), np.linspace(0, HEIGHT - 1, n)
    gx, gy = np.meshgrid(xs, ys)
    measured = np.column_stack([gx.ravel(), gy.ravel()])
    # invert distorted = ideal + delta(ideal) by fixed-point iteration (mm)
    d_mm = (measured - PP_PX) * PITCH_MM
    ideal = d_mm.copy()
    for _ in range(50):
        x, y = ideal[:, 0], ideal[:, 1]
        r2 = x * x + y * y
        radial = k1 * r2 + k2 * r2 * r2
        delta = np.column_stack([x * radial + p1 * (r2 + 2 * x * x), y * radial + 2 * p1 * x * y])
        ideal = d_mm - delta
    f_mm = FOCAL_PX * PITCH_MM
    w = np.column_stack([-ideal[:, 0], -ideal[:, 1], np.full(len(ideal), f_mm)])
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    return xs, ys, w.reshape(n, n, 3), measured


@pytest.mark.parametrize(
    "k1, k2, p1, chosen",
    [(-2e-3, 0.0, 0.0, None), (-2e-3, 2e-4, 0.0, "radial"), (-2e-3, 0.0, 4e-4, None)],
)
def test_export_round_trip_through_tetra3rs(k1, k2, p1, chosen):
    """Radial-only (both forms exact), with an r^5 term (only radial is exact), decentred."""
    xs, ys, grid, pixels = _brown_grid(k1, k2, p1)
    export = fit_tetra3_model(xs, ys, grid, focal_px=FOCAL_PX, principal_point_px=PP_PX,
                              width_px=WIDTH, height_px=HEIGHT)  # fmt: skip
    if chosen:
        assert export.fit["chosen"] == chosen
    stated = export.fit[f"{export.fit['chosen']}_forward"]
    assert stated["max_px"] < 0.02  # the lens is inside both forms' reach
    camera = tetra3_camera(Tetra3Export.from_dict(export.to_dict()))
    d = grid.reshape(-1, 3)
    centre = np.array([(WIDTH - 1) / 2, (HEIGHT - 1) / 2])
    projected = np.array(
        [camera.tanplane_to_pixel(float(-v[0] / v[2]), float(-v[1] / v[2])) for v in d]
    )
    err = np.linalg.norm(projected + centre - pixels, axis=1)
    assert err.max() <= stated["max_px"] + 1e-6
    assert np.sqrt(np.mean(err**2)) <= stated["rms_px"] + 1e-6
    # the station's own evaluation of the export is tetra3rs's
    ours = export.project_px(d)
    assert np.abs(ours - (projected + centre)).max() < 1e-6
    # and back: tetra3rs's pixel -> tangent plane against the map's directions
    back = np.array([camera.pixel_to_tanplane(*map(float, p - centre)) for p in pixels])
    angle_arcsec = np.degrees(np.hypot(back[:, 0] + d[:, 0] / d[:, 2],
                                       back[:, 1] + d[:, 1] / d[:, 2])) * 3600  # fmt: skip
    assert angle_arcsec.max() < 3 * stated["max_px"] / FOCAL_PX * 206265 + 0.01


def test_polynomial_term_order_is_tetra3rs_order():
    """Coefficient k of tetra3rs's PolynomialDistortion multiplies (x/s)^p (y/s)^q in
    `poly_terms` order (probed with one coefficient at a time)."""
    import tetra3rs

    order, scale = 4, 320.0
    terms = poly_terms(order)
    x, y = 0.3 * scale, 0.7 * scale
    for k, (p, q) in enumerate(terms):
        a = [0.0] * len(terms)
        a[k] = 1.0
        model = tetra3rs.PolynomialDistortion(order, scale, a, [0.0] * len(terms))
        xd, yd = model.distort(x, y)
        assert xd - x == pytest.approx(scale * 0.3**p * 0.7**q, rel=1e-9)
        assert yd == pytest.approx(y)
