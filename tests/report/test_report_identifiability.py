"""The distortion section leads with the direction map and says when the principal point is not
identified (issue 11); the gauge-dependent value appears only in a labelled row."""

from __future__ import annotations

from procedures.registry import BUILT_IN
from station.report import write_report

IDENTIFIABILITY = {
    "param_names": ["focal_mm", "cx_px", "cy_px", "m_u_deg", "m_v_deg", "m_w_deg"],
    "degenerate_pairs": [{"parameters": ["cx_px", "m_v_deg"], "correlation": -0.999986}],
    "pp_misalignment_max_abs_correlation": 0.999986,
    "condition_number": 5.2e5,
    "near_null": False,
    "near_null_direction": {"cx_px": 0.32, "m_v_deg": -0.32},
}


def _html(base_results, tmp_path, run_factory, identified: bool) -> str:
    section = base_results["distortion"]
    section.update(
        direction_map={
            "frame": "sensor" if identified else "platform",
            "frame_meaning": "unit vectors in the platform (stage, nominal) frame",
            "grid": "results/direction_map.npz",
            "holdout_rms_px": 0.024,
            "holdout_angle_rad": 3.1e-6,
            "validity_region_px": {"x": [80.0, 2250.0], "y": [90.0, 2240.0]},
        },
        principal_point_identified=identified,
        principal_point_identification="correlated at |rho| = 0.999986 (> 0.99)",
        identifiability=IDENTIFIABILITY,
        model_selection_spread={
            "models": ["brown", "polynomial3"],
            "principal_point_px": [0.3, 0.2],
        },
        mounting_prior=None,
    )
    run = run_factory(tmp_path / f"r{identified}", result_sections=base_results)
    paths = write_report(run, procedures=BUILT_IN, renders=False)
    return paths.html.read_text(encoding="utf-8")


def test_not_identified_principal_point_is_said_so(base_results, tmp_path, run_factory) -> None:
    html = _html(base_results, tmp_path, run_factory, identified=False)
    assert html.index("pixel -&gt; direction map") < html.index("parameter split")
    assert "not identified (see identifiability)" in html
    assert "gauge-dependent principal point" in html
    assert "principal point 1-sigma" not in html
    assert "NOT identified" in html and "alignment cube" in html
    assert "cx_px / m_v_deg" in html


def test_identified_principal_point_keeps_its_rows(base_results, tmp_path, run_factory) -> None:
    html = _html(base_results, tmp_path, run_factory, identified=True)
    assert "principal point 1-sigma" in html and "NOT identified" not in html
