"""Identifiability of the joint fit (correlations, near-null direction), the mounting prior and
the model-selection spread, on noisy synthetic Brown data (tests/analysis/test_camera_models)."""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis import geometry
from station.analysis.camera_fit import fit_camera_model
from station.analysis.camera_prior import MountingPrior
from station.analysis.camera_selection import ModelScore, ModelSelection
from station.errors import AnalysisError
from tests.analysis.test_camera_models import MIS, PITCH_UM, PP, SENSOR, _directions, _forward

NOISE_PX = 0.01
ARCSEC_PX = 51.5 * np.radians(1 / 3600) / (PITCH_UM * 1e-3)  # 0.038 px per arcsec


@pytest.fixture(scope="module")
def noisy():
    s_true = _directions()
    s_nom = s_true @ geometry.rotation_uvw(*MIS).T
    rng = np.random.default_rng(7)
    return s_nom, _forward(s_true, PP) + rng.normal(0.0, NOISE_PX, (len(s_true), 2))


def _fit(noisy, name="brown", **kw):
    s_nom, pixels = noisy
    return fit_camera_model(name, s_nom, pixels, SENSOR, **kw)


def test_principal_point_and_mounting_are_flagged_degenerate(noisy):
    ident = _fit(noisy).identifiability
    pairs = {tuple(p["parameters"]): p["correlation"] for p in ident["degenerate_pairs"]}
    assert pairs[("cx_px", "m_v_deg")] < -0.99 and pairs[("cy_px", "m_u_deg")] > 0.99
    assert ident["pp_misalignment_max_abs_correlation"] > 0.99
    # the near-null direction is principal point against misalignment
    assert set(ident["near_null_direction"]) == {"cx_px", "cy_px", "m_u_deg", "m_v_deg"}
    assert ident["condition_number"] > 1e4
    rho = np.array(ident["correlation"])
    assert np.allclose(rho, rho.T) and np.allclose(np.diag(rho), 1.0)


def test_prior_constrains_the_misalignment_and_keeps_pixel_scatter(noisy):
    free = _fit(noisy, "polynomial", order=3)
    wrong = MountingPrior(tuple(np.add(MIS, (0.01, -0.01, 0.0))), 5.0)  # 36 arcsec off
    pulled = _fit(noisy, "polynomial", order=3, mounting_prior=wrong)
    # a prior far from the data's pull moves the misalignment to within a few sigma of it
    assert np.all(np.abs(pulled.misalignment_deg - wrong.attitude_deg) * 3600 < 3 * 5.0)
    assert np.all(np.abs(free.misalignment_deg - wrong.attitude_deg)[:2] * 3600 > 20.0)
    right = _fit(noisy, "polynomial", order=3, mounting_prior=MountingPrior(MIS, 5.0))
    # posterior sigma of the misalignment at most the prior's; pixel residuals alone in rms_px
    assert np.all(right.misalignment_sigma_deg[:2] * 3600 <= 5.0 + 1e-9)
    assert right.rms_px == pytest.approx(NOISE_PX, rel=0.15)
    assert right.n_points == free.n_points
    # the prior separates the principal point: within 3 sigma, sigma near f * 5 arcsec / pitch
    err = right.principal_point_px - PP
    assert np.all(np.abs(err) < 3 * right.principal_point_sigma_px)
    assert np.all(right.principal_point_sigma_px < 5.0 * ARCSEC_PX * 1.2)
    assert right.to_dict()["mounting_prior"] == {"attitude_deg": list(MIS), "sigma_arcsec": 5.0}
    # with the prior the polynomial keeps the tilt-like quadratic fields
    assert "q_tilt_u" in right.param_names and "q_tilt_u" not in free.param_names


def test_mounting_prior_parse_and_errors():
    prior = MountingPrior.parse("0.05,-0.03,0.2;5")
    assert prior.attitude_deg == (0.05, -0.03, 0.2) and prior.sigma_arcsec == 5.0
    for text in ("0.05,-0.03;5", "a,b,c;5", "0,0,0"):
        with pytest.raises(AnalysisError, match="u,v,w;sigma_arcsec"):
            MountingPrior.parse(text)
    with pytest.raises(AnalysisError, match="> 0 arcsec"):
        MountingPrior((0.0, 0.0, 0.0), 0.0)


def _score(label, rms, n_values, pp, f=51.5, f_sigma=float("nan"), pp_sigma=(float("nan"),) * 2):
    return ModelScore(
        label, label, {}, 10, rms, rms, {}, n_values, f, pp, (0.0, 0.0, 0.0), f_sigma, pp_sigma
    )


def test_model_selection_spread_over_equally_good_models():
    # best 0.0100 px over 200 values: sigma 0.0005 px, ties up to 0.0110 px
    scores = [
        _score("a", 0.0100, 200, (10.0, 20.0)),
        _score("b", 0.0108, 200, (10.6, 19.5), f=51.501),
        _score("c", 0.0115, 200, (30.0, 0.0)),
    ]
    selection = ModelSelection(scores, "a")
    assert [s.label for s in selection.equally_good()] == ["a", "b"]
    spread = selection.spread("a")
    assert spread["models"] == ["a", "b"]
    assert spread["principal_point_px"] == pytest.approx([0.6, 0.5])
    assert spread["focal_mm"] == pytest.approx(0.001)
    # the model used is always compared, even when it does not tie
    assert selection.spread("c")["principal_point_px"] == pytest.approx([20.0, 20.0])


def test_model_selection_spread_beyond_noise():
    # a (used): f sigma 0.3 um, pp sigma 0.2 px; b: f sigma 0.5 um, pp sigma (0.25, 0.2) px.
    # f differs by 0.2 um: within the noise of the difference (sqrt(0.5**2 - 0.3**2) = 0.4 um);
    # pp x differs by 1.0 px: beyond it by sqrt(1 - (0.25**2 - 0.2**2)); pp y by 0.1 px with
    # equal sigmas: all of it beyond the noise bound (0)
    scores = [
        _score("a", 0.0100, 200, (10.0, 20.0), f=51.5, f_sigma=3e-4, pp_sigma=(0.2, 0.2)),
        _score("b", 0.0101, 200, (11.0, 20.1), f=51.5002, f_sigma=5e-4, pp_sigma=(0.25, 0.2)),
    ]
    spread = ModelSelection(scores, "a").spread("a")
    assert spread["focal_mm"] == pytest.approx(2e-4)
    assert spread["focal_mm_beyond_noise"] == 0.0
    assert spread["principal_point_px_beyond_noise"] == pytest.approx(
        [np.sqrt(1.0 - (0.25**2 - 0.2**2)), 0.1]
    )
