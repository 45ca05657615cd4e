"""Synthetic run directories for the report tests (keys as in the run-directory spec)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from procedures.sky.results import SkyResults

OVERSAMPLING = 4
WINDOW_PX = 7


def epsf_samples(sigma_px: float = 0.45) -> np.ndarray:
    """Gaussian ePSF sampled every 1/M px over a 7 px window: [28, 28]."""
    n = OVERSAMPLING * WINDOW_PX
    coords_px = (np.arange(n) - (n - 1) / 2) / OVERSAMPLING
    x, y = np.meshgrid(coords_px, coords_px)
    return np.exp(-(x**2 + y**2) / (2 * sigma_px**2))


def scurve_arrays() -> dict[str, np.ndarray]:
    """A 21 x 3 scan: CoG error a sine of amplitude 0.057 px, resampling ten times smaller."""
    gx, gy = np.meshgrid(np.linspace(-0.5, 0.5, 21), np.linspace(-0.2, 0.2, 3))
    offsets = np.column_stack([gx.ravel(), gy.ravel()])
    sine = 0.057 * np.sin(2 * np.pi * offsets)
    return {"true_offset_px": offsets, "err_cog": sine, "err_resampling": 0.1 * sine}


def distortion_arrays() -> dict[str, np.ndarray]:
    """15 x 15 points over a 2336 px detector, radial distortion up to ~4 px at the corners."""
    g = np.linspace(50, 2286, 15)
    gx, gy = np.meshgrid(g, g)
    pixels = np.column_stack([gx.ravel(), gy.ravel()])
    centred = pixels - 1167.5
    r2 = np.sum(centred**2, axis=1, keepdims=True) / 1167.5**2
    displacement = 2.0 * r2 * centred / 1167.5
    rng = np.random.default_rng(7)
    return {
        "pixels_px": pixels,
        "displacement_px": displacement,
        "residual_pinhole": displacement + rng.normal(0, 0.05, displacement.shape),
        "residual_brown": rng.normal(0, 0.02, displacement.shape),
    }


def results(scurve_rms_px: float = 0.004) -> dict:
    return {
        "reference-psf": {
            "oversampling": OVERSAMPLING,
            "window_px": WINDOW_PX,
            "centroid_px": [3.01, 2.98],
            "energy_above_nyquist": 1.2e-4,
            "m_sufficient": True,
            "recommended_m": 4,
            "estimated_offsets_px": [
                [-0.5 + 0.25 * i, -0.5 + 0.25 * j] for j in range(4) for i in range(4)
            ],
            "flux_relative": [1.0] * 16,
        },
        "scurve": {
            "default_algorithm": "resampling",
            "algorithms": {
                "cog": {
                    "rms_x_px": 0.040,
                    "rms_y_px": 0.041,
                    "pv_x_px": 0.11,
                    "pv_y_px": 0.11,
                    "random_x_px": 0.002,
                    "random_y_px": 0.002,
                },
                "resampling": {
                    "rms_x_px": scurve_rms_px,
                    "rms_y_px": 0.005,
                    "pv_x_px": 0.012,
                    "pv_y_px": 0.013,
                    "random_x_px": 0.002,
                    "random_y_px": 0.002,
                },
            },
            "truth": {"cog": {"rms_x_px": 0.0400, "rms_y_px": 0.0401}},
            "noise_model": {"read_noise_adu": 2.4712, "gain_e_per_adu": 2.1587},
        },
        "distortion": {
            "model": "brown",
            "focal_mm": 51.5031,
            "focal_sigma_mm": 0.0008,
            "principal_point_px": [3.49, 2.01],
            "principal_point_sigma_px": [0.02, 0.02],
            "principal_point_rotation_px": [3.48, 1.99],
            "residual_rms_px": 0.021,
            "holdout_rms_px": 0.024,
            "models": {
                "pinhole": {"holdout_rms_px": 2.1, "residual_rms_px": 2.0, "focal_mm": 51.58},
                "brown": {"holdout_rms_px": 0.024, "residual_rms_px": 0.021, "focal_mm": 51.5031},
            },
            "angular_distance_classic_rad": 5.0e-5,
            "angular_distance_calibrated_rad": 5.5e-6,
            "estimators": {
                "lms_raw": {"focal_mm": 51.582, "principal_point_px": [-30.9, -2.0]},
                "ekf_raw": {"focal_mm": 51.5813, "principal_point_px": [-28.0, -2.2]},
                "lms_corrected": {"focal_mm": 51.5031, "principal_point_px": [3.5, 2.0]},
                "ekf_corrected": {"focal_mm": 51.5022, "principal_point_px": [3.5, 2.0]},
            },
            "truth": {"focal_mm": 51.5, "principal_point_px": [3.5, 2.0]},
        },
    }


# A simulated bench's truth as run.json records it: scalars, nested tables, a long array.
TRUTH = {
    "focal_mm": 51.5,
    "principal_point_px": [1171.0, 1169.5],
    "projection": "pinhole",
    "distortion_map": None,
    "optics": {"apodisation_edge_amplitude": 1.0, "f_number": 1.2, "field_zernike_waves_rms": {}},
    "distortion": {"k1": 2.1e-5, "k2": 0.0, "p3": 0.0},
    "platform_direction_grid": {
        "directions": [[0.04598, 0.04598, 0.99788]] * 60,
        "pixels_px": [[10.0 * i, 20.0] for i in range(60)],
    },
}

ACCEPTANCE = """
[acceptance]
scurve_rms_max_px = 0.01
focal_error_max_um = 5.0
holdout_rms_max_px = 0.05
angular_distance_max_arcsec = 2.0
"""


def make_run(
    run_dir: Path,
    *,
    operator: str = "Ada Operator",
    status: str = "success",
    message: str = "",
    result_sections: dict | None = None,
    config: str = ACCEPTANCE,
    arrays: bool = True,
    procedure: str = "full",
) -> Path:
    """Write a complete synthetic run directory and return it."""
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = {
        "run_id": f"run-{run_dir.name}",
        "procedure": procedure,
        "params": {
            "steps_per_pixel": {"value": 4, "unit": ""},
            "read_noise_adu": {"value": 0.0, "unit": "ADU"},
            "gain_e_per_adu": {"value": 0.0, "unit": "e-/ADU"},
            "mounting_prior": {"value": "", "unit": ""},
        },
        "config_hash": "sha256:0123abcd",
        "software": {"station": "0.1.0", "python": "3.11", "numpy": np.__version__},
        "bench": {"simulated": True, "mount": "detector", "seed": 1234},
        "truth": TRUTH,
        "operator": operator,
        "sensor_serial": "SN-0042",
        "created": "2025-01-01T12:00:00Z",
    }
    (run_dir / "run.json").write_text(json.dumps(meta), encoding="utf-8")
    (run_dir / "config.toml").write_text(config, encoding="utf-8")
    events = [{"event": "start"}, {"event": "stop", "status": status, "message": message}]
    (run_dir / "events.jsonl").write_text("\n".join(json.dumps(e) for e in events) + "\n")
    sections = results() if result_sections is None else result_sections
    (run_dir / "results.json").write_text(json.dumps(sections), encoding="utf-8")
    if arrays:
        (run_dir / "results").mkdir(exist_ok=True)
        np.savez(
            run_dir / "results/reference_epsf.npz",
            samples=epsf_samples(),
            oversampling=OVERSAMPLING,
        )
        np.savez(run_dir / "results/scurve.npz", **scurve_arrays())
        np.savez(run_dir / "results/distortion.npz", **distortion_arrays())
    return run_dir


@pytest.fixture
def good_run(tmp_path: Path) -> Path:
    return make_run(tmp_path / "good")


@pytest.fixture
def run_factory():
    """`make_run` itself, for tests that need a variant run."""
    return make_run


@pytest.fixture
def base_results() -> dict:
    """A fresh copy of the complete results.json sections."""
    return results()


def sky_section(rms: dict, calibration_run: str = "") -> dict:
    """A sky results section as `station sky` writes it (procedures/sky/results.py): the pooled
    residual RMS per line (arcsec) and the calibration run it checked; the rest empty."""
    return SkyResults(
        images=2,
        identified=2,
        skipped=[],
        saturated_stars=0,
        residual_rms_arcsec=rms,
        eq13_rad={},
        eq14_j={},
        attitude_sigma_arcsec={},
        stated_direction_sigma_arcsec={},
        coverage_within_1_sigma=None,
        scoring={},
        all_frames={},
        places={},
        radial_trend={},
        camera_export={},
        calibration={"run": calibration_run} if calibration_run else {},
        database={},
        frames=[],
    ).to_json()
