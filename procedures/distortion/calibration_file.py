"""calibration.json: the product a sensor team loads (docs/results.md), written from the camera
model fit and the results section; the pixel -> direction grid it names; the tetra3rs export."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from station.analysis.tetra3_export import fit_tetra3_model
from station.compare import Calibrated, CalibrationFigures
from station.errors import StationError
from station.files import atomic_write_text, to_jsonable
from station.runfile import Run, software_versions

from .results import DistortionResults

DIRECTION_GRID_N = 33  # nodes per side of the pixel -> direction grid


def direction_grid(fit, frame: str, n: int) -> dict[str, np.ndarray]:
    """Pixel -> unit direction on an n x n grid over the whole array.

    Parameters
    ----------
    fit : CameraModelFit
        The camera model.
    frame : str
        ``sensor`` or ``platform`` (the nominal stage frame, by the fitted misalignment).
    n : int
        Nodes per side.

    Returns
    -------
    dict of str to numpy.ndarray
        ``x_px`` [n], ``y_px`` [n] (px) and ``directions`` [n, n, 3] (unit vectors),
        ``directions[j, i]`` at ``(x_px[i], y_px[j])``.
    """
    xs = np.linspace(0.0, fit.width_px - 1.0, n)
    ys = np.linspace(0.0, fit.height_px - 1.0, n)
    gx, gy = np.meshgrid(xs, ys)
    d = fit.inverse(np.column_stack([gx.ravel(), gy.ravel()]), nominal=frame == "platform")
    return {"x_px": xs, "y_px": ys, "directions": d.reshape(n, n, 3)}


def _tetra3rs_export(fit, region_px) -> dict[str, Any]:
    """The map as a tetra3rs CameraModel (`station.analysis.tetra3_export`, docs/results.md),
    fitted to the sensor-frame direction grid over the validity region."""
    grid = direction_grid(fit, "sensor", DIRECTION_GRID_N)
    try:
        return fit_tetra3_model(
            grid["x_px"], grid["y_px"], grid["directions"], focal_px=fit.focal_mm / fit.pitch_mm,
            principal_point_px=fit.principal_point_px, width_px=fit.width_px,
            height_px=fit.height_px, region_px=region_px,
        ).to_dict()  # fmt: skip
    except StationError as error:
        return {"unavailable": str(error)}


def write_calibration(run: Run, config_hash: str, fit, results: DistortionResults) -> None:
    """calibration.json: the product a sensor team loads (docs/results.md), in this order: the
    pixel -> direction map (identified), then the parameter split with its identifiability.

    Parameters
    ----------
    run : Run
        The run; ``calibration.json`` is written into its folder.
    config_hash : str
        The hash of the run's bench config.
    fit : CameraModelFit
        The selected camera model, fitted to every point.
    results : DistortionResults
        The finished results section.
    """
    region = results.validity_region_px.to_json()
    lut_frame = (
        "sensor frame of the fitted split (ideal pixel = pinhole image with the fitted focal "
        "length and principal point); "
        + (
            "identified"
            if results.principal_point_identified
            else "not identified: use it only together with the fitted misalignment"
        )
    )
    calibration = {
        "direction_map": results.direction_map.to_json(),
        "parameter_split": {
            "principal_point_identified": results.principal_point_identified,
            "principal_point_identification": results.principal_point_identification,
            "focal_gauge_dependent": results.focal_gauge_dependent,
            "focal_identification": results.focal_identification,
            "gauge_invariant": results.gauge_invariant,
            "identifiability": results.identifiability,
            "model_selection_spread": results.model_selection_spread,
            "model_selection": results.model_selection,
            "mounting_prior": results.mounting_prior,
            "focal_uncertainty_mm": results.focal_uncertainty_mm,
            "principal_point_uncertainty_px": results.principal_point_uncertainty_px,
        },
        "model": fit.to_dict(),
        "focal_mm": fit.focal_mm,
        "focal_sigma_mm": fit.focal_sigma_mm,
        "principal_point_px": fit.principal_point_px.tolist(),
        "principal_point_sigma_px": fit.principal_point_sigma_px.tolist(),
        "validity_region_px": region,
        "residual_rms_px": results.residual_rms_px,
        "holdout_rms_px": results.holdout_rms_px,
        "config_hash": config_hash,
        "software": software_versions(),
        "lookup_grid": "results/distortion_lut.npz",
        "lookup_grid_frame": lut_frame,
        "uncertainty": results.uncertainty.to_json(),
    }
    try:
        camera_matrix, dist = fit.opencv()
        calibration["opencv"] = {
            "camera_matrix": camera_matrix.tolist(),
            "dist_coeffs": list(map(float, np.ravel(dist))),
            "frame": f"OpenCV camera frame (x right, y down, z the optical axis) of the "
            f"fitted split; {lut_frame.split('; ', 1)[1]}",
        }
    except StationError as error:
        calibration["opencv"] = {"unavailable": str(error)}
    calibration["tetra3rs"] = _tetra3rs_export(fit, region)
    text = json.dumps(calibration, indent=2, default=to_jsonable)  # in order: the map leads
    atomic_write_text(run.path / "calibration.json", text)


def _stated_uncertainties(cal: dict[str, Any]) -> tuple[float, list[float], str]:
    """(focal length mm, principal point px (x, y), what they are) of a calibration: the
    combined standard uncertainty u_c of its budgets, or, in a file written before the budgets,
    the fit's sigma."""
    split = cal.get("parameter_split", {})
    if "focal_uncertainty_mm" in split and "principal_point_uncertainty_px" in split:
        u_pp = split["principal_point_uncertainty_px"]
        return split["focal_uncertainty_mm"], u_pp, "combined standard uncertainty u_c"
    return cal["focal_sigma_mm"], cal["principal_point_sigma_px"], "fit sigma (no u_c stated)"


def calibration_figures(cal: dict[str, Any]) -> CalibrationFigures:
    """What `station compare` compares in a calibration.json.

    Parameters
    ----------
    cal : dict
        A parsed calibration.json.

    Returns
    -------
    CalibrationFigures
        Focal length (mm) and principal point (px) with their u_c (or fit sigma in an older
        file), the misalignment (deg) and the model's own parameters (model unit, named
        ``<model>.<parameter>``) with their fit sigma; the model name and the config hash.
        Raises KeyError, TypeError or IndexError on a file of wrong types.
    """
    u_focal, u_pp, what = _stated_uncertainties(cal)
    rows = [("focal_length", "mm", cal["focal_mm"], u_focal)]
    rows += [
        (f"principal_point_{axis}", "px", cal["principal_point_px"][i], u_pp[i])
        for i, axis in enumerate("xy")
    ]
    model = cal["model"]
    if "misalignment_deg" in model:
        rows += [
            (f"misalignment_{axis}", "deg", model["misalignment_deg"][i])
            + (model["misalignment_sigma_deg"][i],)
            for i, axis in enumerate("uvw")
        ]
    rows += [
        (f"{model['model']}.{p}", "model unit", value, model["param_sigma"].get(p, float("nan")))
        for p, value in model.get("params", {}).items()
        # focal length, principal point and misalignment are compared above
        if p not in ("focal_mm", "cx_px", "cy_px") and not p.startswith("m_")
    ]
    return CalibrationFigures(
        [Calibrated(*row) for row in rows], what, model.get("model"), cal.get("config_hash")
    )
