"""The typed results sections ``scurve`` and ``reference-psf`` (results.py of each package): a
stored section reads and writes back key for key, value for value; a half-written one reads."""

from __future__ import annotations

import copy

from procedures.reference_psf.results import SCHEMA_VERSION as REFERENCE_SCHEMA
from procedures.reference_psf.results import ReferencePsfResults
from procedures.scurve import Scurve
from procedures.scurve.results import CAO_SIMULATION_PX, SCHEMA_VERSION, ScurveResults


def _row(rms_px: float, phase: bool) -> dict:
    row = {
        "rms_x_px": rms_px,
        "rms_y_px": rms_px * 1.1,
        "pv_x_px": 3 * rms_px,
        "pv_y_px": 3 * rms_px,
        "random_x_px": 0.002,
        "random_y_px": 0.0021,
        "rotation_deg": 0.0,
        "scale": 1.0,
        "bad_windows": 0,
        "constrained_fits": None,
        "stated_random_x_px": None,
        "stated_random_y_px": 0.0019,
        "random_kurtosis_x": 3.1,
        "random_kurtosis_y": None,
        "random_dark_sd_x_px": 0.0001,
        "random_dark_sd_y_px": None,
        "random_dark_repeats": 8,
        "crb_ratio_x": 1.2,
        "crb_ratio_y": None,
    }
    if phase:
        row.update(
            rms_debiased_x_px=rms_px * 0.9,
            rms_debiased_y_px=rms_px,
            node_sigma_x_px=0.001,
            node_sigma_y_px=0.001,
            scatter={"stage_consistent": True, "visit_scatter_px": [0.004, 0.005]},
        )
    return row


def _truth(rms_px: float, phase: bool) -> dict:
    keep = ("rms_x_px", "rms_y_px", "pv_x_px", "pv_y_px", "random_x_px", "random_y_px")
    row = {k: v for k, v in _row(rms_px, phase).items() if k in keep}
    row["random_coverage"] = {"within_1_sigma": 0.68}
    if phase:
        row.update({k: v for k, v in _row(rms_px, phase).items() if "debiased" in k or "node" in k})
        row["scatter"] = {"stage_consistent": None}
    return row


def _section(phase: bool) -> dict:
    section = {
        "default_algorithm": "resampling",
        "default_choice": {"reason": "r", "fallback": False, "scan_evidence": {"prior": "cog"}},
        "algorithms": {"cog": _row(0.04, phase), "resampling": _row(0.006, phase)},
        "paper": dict(CAO_SIMULATION_PX),
        "scan": "phase" if phase else "grid",
        "positions": 400,
        "frames_per_position": 5,
        "noise_model": {
            "read_noise_adu": 2.5,
            "gain_e_per_adu": 2.0,
            "bias_adu": 0.0,
            "dark_level_adu": 100.0,
        },
        "dropped_terms": [],
        "cramer_rao": {"sigma_x_px": 0.0015, "sigma_y_px": 0.0016},
        "uncertainty": {"algorithms": {"resampling": {"random_x_px": {"value": 0.002}}}},
        "truth": {"cog": _truth(0.039, phase), "resampling": _truth(0.005, phase)},
        "reference_registration": {"method": "model-free"},
        "schema_version": SCHEMA_VERSION,
    }
    if phase:
        section["phase"] = {"nodes": 100, "visits_per_node": 4, "stage_accuracy_stated_px": None}
        section["epsf_model_fit"] = {"chi2_dof": 1.02, "noise": "estimated"}
    return section


def test_a_stored_section_writes_back_key_for_key():
    for phase in (True, False):
        section = _section(phase)
        stored = copy.deepcopy(section)
        res = ScurveResults.from_json(section)
        assert res.to_json() == stored
        assert (res.algorithms["cog"].phase is None) is not phase
        assert res.default is res.algorithms["resampling"]
        assert res.default.stage_consistent is (True if phase else None)
        assert res.budgets("resampling") == {"random_x_px": {"value": 0.002}}
        assert res.budgets("cog") == {}


def test_a_half_written_section_reads_with_missing_figures_as_none():
    res = ScurveResults.from_json({"algorithms": {"odd": 3, "cog": {"rms_x_px": "x"}}})
    assert res.default is None and res.truth is None and res.phase is None
    assert res.algorithms["odd"].rms_x_px is None
    assert res.algorithms["cog"].rms_x_px == "x"  # kept as stored; the report shows a dash
    assert ScurveResults.from_json("not a table").algorithms == {}


def test_the_acceptance_extractor_reads_the_default_row():
    (spec,) = Scurve.acceptance_limits.values()
    rows = list(spec.extract(_section(phase=False)))
    assert rows == [
        ("S-curve RMS x (resampling)", 0.006, ""),
        ("S-curve RMS y (resampling)", 0.006 * 1.1, ""),
    ]
    missing = list(spec.extract({"algorithms": {}}))
    assert [value for _, value, _ in missing] == [None, None]


def test_the_reference_section_writes_back_key_for_key():
    section = {
        "oversampling": 4,
        "window_px": 7,
        "centroid_px": [0.003, 0.004],
        "window_origin_px": [125, 125],
        "energy_above_nyquist": 2.4e-4,
        "m_sufficient": False,
        "recommended_m": 10,
        "spectrum_slope": -5.6,
        "estimated_offsets_px": [[-0.5, -0.5]],
        "commanded_offsets_px": [[-0.49, -0.51]],
        "flux_relative": [1.0],
        "flux_adu": 3987.0,
        "offset_registration": {"method": "pupil-model", "noise_source": "estimated"},
        "schema_version": REFERENCE_SCHEMA,
    }
    assert ReferencePsfResults.from_json(copy.deepcopy(section)).to_json() == section
    truth = {
        "true_offsets_px": [[-0.5, -0.5]],
        "commanded_offset_error_rms_px": 0.004,
        "estimated_offset_error_rms_px": 0.001,
        "model_free_offset_error_rms_px": 0.002,
        "pupil_model_offset_error_rms_px": 0.001,
    }
    with_truth = {**section, "truth": truth}
    res = ReferencePsfResults.from_json(copy.deepcopy(with_truth))
    assert res.to_json() == with_truth
    assert res.truth.estimated_offset_error_rms_px == 0.001
    assert ReferencePsfResults.from_json([]).oversampling is None
