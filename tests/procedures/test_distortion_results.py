"""The typed distortion results (`procedures.distortion.results`): a section reads and writes
back key for key, a hand-edited or half-written one reads leniently, another schema is refused,
and the readers of the report, sign-off, study and compare read through it."""

from __future__ import annotations

import json
import math

import pytest

from procedures.distortion import Distortion
from procedures.distortion.calibration_file import calibration_figures
from procedures.distortion.results import SCHEMA_VERSION, DistortionResults, read_section
from station.errors import ResultsSchemaTooNew


def _section() -> dict:
    """A section with every key the analysis writes (values of the right JSON types)."""
    region = {"x": [86.1, 2246.2], "y": [82.4, 2242.5]}
    angle_set = {"signed": 0.00015, "absolute": 0.11, "pairs": 97020}
    budget = {"value": 51.5, "combined_standard_uncertainty": 1.8e-4, "contributions": []}
    return {
        "direction_map": {
            "frame": "platform",
            "frame_meaning": "unit vectors in the platform frame",
            "grid": "results/direction_map.npz",
            "grid_nodes_per_side": 33,
            "holdout_rms_px": 0.0082,
            "holdout_angle_rad": 1.05e-6,
            "validity_region_px": region,
        },
        "principal_point_identified": False,
        "principal_point_identification": "correlated",
        "focal_gauge_dependent": True,
        "focal_identification": "gauge-dependent",
        "gauge_invariant": ["direction_map", "inter-star angles"],
        "identifiability": {"param_names": ["focal_mm"], "condition_number": 9.9e5},
        "model_selection_spread": {"focal_mm": 1.5e-4, "models": ["brown"]},
        "mounting_prior": None,
        "model": "brown",
        "algorithm": "epsf_model",
        "focal_mm": 51.4996,
        "focal_sigma_mm": 1.7e-4,
        "principal_point_px": [1170.99, 1169.72],
        "principal_point_sigma_px": [0.14, 0.13],
        "misalignment_deg": [0.05, -0.03, 0.2],
        "residual_rms_px": 0.0081,
        "holdout_rms_px": 0.0082,
        "models": {
            "brown": {
                "holdout_rms_px": 0.0082,
                "holdout_sigma_px": 0.0002,
                "residual_rms_px": 0.0081,
                "n_params": 12,
                "status": "fitted",
            },
            "zernike": {"status": "dropped: too few points"},
        },
        "models_dropped": {"zernike": "too few points"},
        "model_selection": {"chosen": "brown", "tied": ["brown"], "model_stated": False},
        "fixed_parameters": {},
        "angular_distance_classic_rad": 4.26e-6,
        "angular_distance_calibrated_rad": 9.75e-8,
        "angle_set_deviation": {"classic": angle_set, "calibrated": angle_set},
        "quest_attitude_scatter_rad": {"classic": 4.0e-4, "calibrated": 6.8e-6},
        "angular_distance_pairs": "ordered (eq. 13 as printed)",
        "vector_metrics_points": "in-sample",
        "angular_distance_holdout_rad": {"classic": 4.3e-6, "calibrated": 9.9e-8},
        "angle_set_deviation_holdout": {"classic": angle_set, "calibrated": angle_set},
        "quest_attitude_scatter_holdout_rad": {"classic": 4.1e-4, "calibrated": 7.1e-6},
        "estimators": {
            "lms_raw": {
                "focal_mm": 51.556,
                "focal_sigma_mm": 0.001,
                "principal_point_px": [1183.5, 1180.3],
                "converged": True,
                "pixel_sigma_px": 0.39,
            }
        },
        "validity_region_px": region,
        "points": 441,
        "points_rejected": 0,
        "centroid_sigma_px": None,
        "point_sigma_px": 0.0082,
        "references": {"mode": "nearest", "field_h": [[0.0, 0.0]]},
        "noise_model": {
            "read_noise_adu": 5.02,
            "gain_e_per_adu": 1.03,
            "bias_adu": 99.9,
            "source": {"bias": "dark", "read_noise": "dark", "gain": "photon transfer"},
        },
        "roll_centre_px": [1166.8, 1162.5],
        "uncertainty": {
            "method": "GUM",
            "budgets": {"focal_mm": budget},
            "equipment": {"devices": []},
            "warnings": [],
        },
        "focal_uncertainty_mm": 1.8e-4,
        "principal_point_uncertainty_px": [0.15, 0.17],
        "truth": {
            "focal_mm": 51.5,
            "principal_point_px": [1171.0, 1169.5],
            "mounting_misalignment_deg": [0.05, -0.03, 0.2],
            "focal_error_um": -0.36,
            "focal_error_sigmas": -2.16,
            "principal_point_error_px": [-0.007, 0.218],
            "principal_point_error_sigmas": [-0.05, 1.61],
            "principal_point_error_uncertainties": [-0.046, 1.25],
            "focal_error_uncertainties": -1.98,
            "classic_focal_error_um": 56.6,
        },
        "schema_version": SCHEMA_VERSION,
    }


def test_a_section_reads_and_writes_back_key_for_key():
    section = _section()
    assert DistortionResults.from_json(json.loads(json.dumps(section))).to_json() == section


def test_absent_optional_parts_stay_absent():
    section = _section()
    for key in ("truth", "roll_centre_px"):
        del section[key]
    out = DistortionResults.from_json(section).to_json()
    assert "truth" not in out and "roll_centre_px" not in out
    assert "principal_point_rotation_px" not in out
    assert out == section


def test_wrong_types_and_missing_keys_read_as_none():
    section = {"focal_mm": "51.5", "holdout_rms_px": True, "models": {"brown": 3}, "points": 1.5}
    r = DistortionResults.from_json(section)
    assert r.focal_mm is None and r.holdout_rms_px is None and r.points is None
    assert r.models == {"brown": None} and r.truth is None and r.direction_map is None
    assert r.budgets.combined_u("focal_mm") is None
    assert r.model_score().holdout_sigma_px is None


def test_a_newer_schema_is_refused_and_a_failed_section_is_none():
    with pytest.raises(ResultsSchemaTooNew, match="newer station"):
        DistortionResults.from_json({"schema_version": SCHEMA_VERSION + 1})
    assert read_section({"distortion": {"error": {"type": "AnalysisError"}}}) is None
    assert read_section({}) is None
    assert read_section({"distortion": _section()}).model == "brown"


def test_acceptance_and_study_read_through_the_results():
    section = _section()
    limits = Distortion.acceptance_limits
    ((_, focal_um, _),) = limits["focal_error_max_um"].extract(section)
    assert focal_um == pytest.approx(abs(51.4996 - 51.5) * 1e3)
    ((_, holdout, _),) = limits["holdout_rms_max_px"].extract(section)
    assert holdout == 0.0082
    ((_, arcsec, _),) = limits["angular_distance_max_arcsec"].extract(section)
    assert arcsec == pytest.approx(9.75e-8 * 180 / math.pi * 3600)
    del section["truth"]
    ((_, missing, note),) = limits["focal_error_max_um"].extract(section)
    assert math.isnan(missing) and "truth" in note
    scored = {q.name: q for q in Distortion.study_scored(_section())}
    assert scored["focal_length"].error == -0.36
    assert scored["focal_length"].sigma == pytest.approx(0.18)
    assert scored["principal_point_y"].sigma == 0.17


def test_compare_reads_the_calibration_through_the_procedure():
    cal = {
        "focal_mm": 51.5,
        "focal_sigma_mm": 0.01,
        "principal_point_px": [1171.0, 1169.5],
        "principal_point_sigma_px": [0.2, 0.3],
        "parameter_split": {"focal_uncertainty_mm": 0.02, "principal_point_uncertainty_px": [1, 2]},
        "model": {
            "model": "brown",
            "misalignment_deg": [0.1, 0.2, 0.3],
            "misalignment_sigma_deg": [0.01, 0.02, 0.03],
            "params": {"focal_mm": 51.5, "k1": 2e-5, "m_u_deg": 0.1},
            "param_sigma": {"k1": 1e-7},
        },
        "config_hash": "sha256:0",
    }
    figures = calibration_figures(cal)
    names = [q.name for q in figures.quantities]
    assert names == [
        "focal_length",
        "principal_point_x",
        "principal_point_y",
        "misalignment_u",
        "misalignment_v",
        "misalignment_w",
        "brown.k1",
    ]
    assert figures.quantities[0].sigma == 0.02 and figures.quantities[2].sigma == 2
    assert figures.uncertainty == "combined standard uncertainty u_c"
    del cal["parameter_split"]
    assert calibration_figures(cal).quantities[0].sigma == 0.01
