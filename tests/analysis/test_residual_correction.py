"""The model-free corrections on top of a parametric camera model (residual spline, partition):
they hold a local bump that no global model holds, are scored by the same k-fold hold-out, enter
the pixel -> direction map, and leave the parameter split (f, pp, mount) and its covariance to the
parametric fit. Synthetic data from an independent forward model (pinhole + eq. 8 written out +
a Gaussian bump like station/configs/sim-lens-map.npz), fixed noise seed."""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis import geometry
from station.analysis.camera_fit import _ideal_mm, _parametric_fields, fit_camera_model
from station.analysis.camera_models import SensorGeometry
from station.analysis.camera_prior import MountingPrior
from station.analysis.camera_selection import select_model
from station.errors import AnalysisError

F_MM, PITCH_UM, N_PX = 51.5, 6.59, 2336
MIS = (0.05, -0.03, 0.2)
PP = np.array([(N_PX - 1) / 2 + 3.5, (N_PX - 1) / 2 + 2.0])
K1, P1, P2 = 2.0e-5, -1.2e-5, -1.0e-5
HALF_PX = N_PX / 2
NOISE_PX = 0.008  # per coordinate, the full-size benches' hold-out floor
CANDIDATES = (
    ("brown", "brown", {}),
    ("partition", "partition", {}),
    ("brown+spline", "brown", {"residual_spline": True}),
)
GEOMETRY = dict(sensor=SensorGeometry(PITCH_UM, N_PX, N_PX, 51.0))


def _pixels(s_true: np.ndarray, bump_px: float) -> np.ndarray:
    """Pinhole + k1 + decentring (eq. 8) + a bump of `bump_px` (sigma 0.2 of the half width,
    centred at (0.6, -0.5) of it, along (1, -0.5)): true pixels [n, 2]."""
    x, y = -F_MM * s_true[:, 0] / s_true[:, 2], -F_MM * s_true[:, 1] / s_true[:, 2]
    r2 = x * x + y * y
    dx = x * K1 * r2 + P1 * (r2 + 2 * x * x) + 2 * P2 * x * y
    dy = y * K1 * r2 + 2 * P1 * x * y + P2 * (r2 + 2 * y * y)
    px = np.column_stack(
        [PP[0] + (x + dx) / (PITCH_UM * 1e-3), PP[1] + (y + dy) / (PITCH_UM * 1e-3)]
    )
    u, v = (px - (N_PX - 1) / 2).T / HALF_PX
    amplitude = bump_px * np.exp(-((u - 0.6) ** 2 + (v + 0.5) ** 2) / (2 * 0.2**2))
    return px + amplitude[:, None] * np.array([1.0, -0.5]) / np.hypot(1.0, 0.5)


def _data(bump_px: float, seed: int = 7):
    a = np.radians(np.linspace(-8.0, 8.0, 21))
    tx, ty = np.meshgrid(np.tan(a), np.tan(a))
    s_true = np.column_stack([tx.ravel(), ty.ravel(), np.ones(tx.size)])
    s_true /= np.linalg.norm(s_true, axis=1, keepdims=True)
    s_nom = s_true @ geometry.rotation_uvw(*MIS).T
    noise = np.random.default_rng(seed).normal(0.0, NOISE_PX, (len(s_true), 2))
    return s_true, s_nom, _pixels(s_true, bump_px) + noise


PRIOR = MountingPrior(MIS, 5.0)


@pytest.fixture(scope="module")
def bumped():
    return _data(bump_px=0.5)


def test_spline_holds_the_bump_in_the_same_holdout(bumped):
    _, s_nom, pixels = bumped
    sel = select_model(s_nom, pixels, **GEOMETRY, candidates=CANDIDATES, mounting_prior=PRIOR)
    scores = {s.label: s for s in sel.scores}
    # without the spline no candidate meets 0.02 px (the bump is narrower than the regions)
    assert scores["brown"].heldout_rms_px > 0.02 and scores["partition"].heldout_rms_px > 0.02
    assert sel.best_label == "brown+spline"
    assert scores["brown+spline"].heldout_rms_px < 0.02
    # the spline is worth parameters, and they are counted
    assert scores["brown+spline"].n_params > scores["brown"].n_params + 10


def test_corrections_leave_the_parameter_split_to_the_parametric_fit(bumped):
    _, s_nom, pixels = bumped
    # a stated pixel sigma: the prior's weight then does not follow the residual scatter
    args = dict(GEOMETRY, mounting_prior=PRIOR, pixel_sigma_px=NOISE_PX)
    brown = fit_camera_model("brown", s_nom, pixels, **args)
    for name, options in (("brown", {"residual_spline": True}), ("partition", {})):
        fit = fit_camera_model(name, s_nom, pixels, **args, **options)
        assert fit.rms_px < 0.6 * brown.rms_px
        # bit-exact: the parametric part is the same computation on one machine: exact by design
        assert fit.params == brown.params and fit.param_names == brown.param_names
        assert np.array_equal(fit.covariance, brown.covariance)
        # the correction is orthogonal to every field of the brown fit at the fitted points
        ideal = _ideal_mm(brown, s_nom)
        fields = _parametric_fields(brown)(ideal).reshape(2 * len(ideal), -1)
        corr = (fit.correction.delta_mm(ideal) / (PITCH_UM * 1e-3)).ravel()
        cosines = fields.T @ corr / np.linalg.norm(fields, axis=0) / np.linalg.norm(corr)
        assert np.max(np.abs(cosines)) < 1e-8
        # so brown refitted on the pixels minus the correction keeps f and pp (not: as before,
        # regional constants and scales absorbing a pp shift and a change of scale)
        refit = fit_camera_model(
            "brown",
            s_nom,
            pixels - fit.correction.delta_mm(ideal) / (PITCH_UM * 1e-3),
            **args,
        )
        assert abs(refit.focal_mm - brown.focal_mm) < 1e-3 * brown.focal_sigma_mm
        assert np.all(
            np.abs(refit.principal_point_px - brown.principal_point_px)
            < 1e-3 * brown.principal_point_sigma_px
        )


def test_the_direction_map_carries_the_spline(bumped):
    s_true, s_nom, pixels = bumped
    fit = fit_camera_model(
        "brown", s_nom, pixels, **GEOMETRY, mounting_prior=PRIOR, residual_spline=True
    )
    brown = fit_camera_model("brown", s_nom, pixels, **GEOMETRY, mounting_prior=PRIOR)
    true_px = _pixels(s_true, 0.5)
    # inverse (Newton through the correction) and forward agree
    assert np.max(np.abs(fit.project(fit.inverse(true_px)) - true_px)) < 1e-6
    # the map's directions (platform frame) against the truth, in px at f / pitch
    scale_px = F_MM / (PITCH_UM * 1e-3)

    def error_px(model):
        d = model.inverse(true_px, nominal=True)
        return np.degrees(np.arccos(np.clip(np.sum(d * s_nom, axis=1), -1, 1)))

    with_spline = np.sqrt(np.mean(np.radians(error_px(fit)) ** 2)) * scale_px
    without = np.sqrt(np.mean(np.radians(error_px(brown)) ** 2)) * scale_px
    assert with_spline < 0.5 * without
    with pytest.raises(AnalysisError, match="no OpenCV form"):
        fit.opencv()


def test_spline_does_not_displace_brown_on_a_brown_lens():
    _, s_nom, pixels = _data(bump_px=0.0)
    sel = select_model(s_nom, pixels, **GEOMETRY, candidates=CANDIDATES, mounting_prior=PRIOR)
    scores = {s.label: s for s in sel.scores}
    # the spline follows the noise only: no better than brown beyond a tie, so not picked
    assert scores["brown+spline"].heldout_rms_px > 0.98 * scores["brown"].heldout_rms_px
    assert sel.best_label in ("brown", "partition")
    # and it is not among the ties of the parametric pick's model-selection spread
    assert "brown+spline" not in sel.spread(sel.best_label)["models"]
