"""The sky check against the simulator's truth (`--truth`): per line the residuals and the
attitude error against the true attitudes, and the floor `true_lens` (the measured centroids'
own error). Only this module reads truth.json, and only when asked."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from station.errors import RunFileError

from .lines import FrameStars
from .places import ARCSEC_PER_RAD
from .results import LINES, FrameFigures

TRUTH_MATCH_PX = 1.5


def read_truth(path: str) -> dict[str, Any]:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise RunFileError(f"{path}: truth file unreadable ({exc})") from exc


def _truth_frame(truth: dict[str, Any], figures: FrameFigures) -> dict[str, Any] | None:
    for entry in truth.get("frames", []):
        if Path(str(entry.get("file", ""))).name == Path(figures.file).name:
            return entry
    return None


def truth_figures(cal, frames: list[FrameStars], truth: dict[str, Any]) -> dict[str, Any]:
    """Figures against the true attitudes and the floor (`true_lens`): the measured centroids'
    error alone, each measured centroid against its true pixel, both through the map."""
    per_line: dict[str, list] = {line: [] for line in LINES}
    errors: dict[str, list] = {line: [] for line in LINES}
    floor = []
    for f in frames:
        entry = _truth_frame(truth, f.figures)
        if entry is None or f.figures.status != "scored":
            continue
        # the true attitude in each line's frame: the map's (sensor or platform); classic and
        # self-calibrated directions are in the sensor convention
        sensor = np.asarray(entry["rotation_icrs_to_sensor"], float)
        platform = np.asarray(entry.get("rotation_icrs_to_platform", sensor), float)
        true_rotation = {
            "calibrated": platform if cal.map_frame == "platform" else sensor,
            "classic": sensor,
            "self_calibrated": sensor,
        }
        stars = entry.get("stars", [])
        true_xy = np.array([[s["x_px"], s["y_px"]] for s in stars], float).reshape(-1, 2)
        if len(true_xy):
            d = np.linalg.norm(f.xy_px[:, None, :] - true_xy[None], axis=2)
            nearest = d.argmin(axis=1)
            close = d[np.arange(len(d)), nearest] < TRUTH_MATCH_PX
            if close.any():
                a = cal.direction_map(f.xy_px[close])
                b = cal.direction_map(true_xy[nearest[close]])
                ang = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))
                floor.append(ang * ARCSEC_PER_RAD)
        row: dict[str, Any] = {}
        for line, fig in f.lines.items():
            rotation = true_rotation[line]
            predicted = f.icrs @ rotation.T
            body = f.lines_directions[line]
            ang = np.arctan2(
                np.linalg.norm(np.cross(predicted, body), axis=1), np.sum(predicted * body, axis=1)
            )
            per_line[line].append(ang * ARCSEC_PER_RAD)
            err = fig["attitude"] @ rotation.T
            vec = _rotation_vector(err) * ARCSEC_PER_RAD
            errors[line].append(vec)
            row[line] = {
                "residual_rms_arcsec": float(np.sqrt(np.mean((ang * ARCSEC_PER_RAD) ** 2))),
                "attitude_error_arcsec": {
                    "cross_boresight": float(np.hypot(vec[0], vec[1])),
                    "roll": float(vec[2]),
                },
            }
        f.figures.truth = row
    out: dict[str, Any] = {"residual_rms_arcsec": {}, "attitude_error_rms_arcsec": {}}
    for line in LINES:
        if per_line[line]:
            values = np.concatenate(per_line[line])
            out["residual_rms_arcsec"][line] = float(np.sqrt(np.mean(values**2)))
            vecs = np.array(errors[line])
            out["attitude_error_rms_arcsec"][line] = {
                "cross_boresight": float(np.sqrt(np.mean(vecs[:, 0] ** 2 + vecs[:, 1] ** 2) / 2)),
                "roll": float(np.sqrt(np.mean(vecs[:, 2] ** 2))),
            }
        else:
            out["residual_rms_arcsec"][line] = None
    out["residual_rms_arcsec"]["true_lens"] = (
        float(np.sqrt(np.mean(np.concatenate(floor) ** 2))) if floor else None
    )
    out["note"] = (
        "residuals against the true attitude hold the map frame's rotation (the mounting for a "
        "platform-frame map, the principal point offset for classic); true_lens is the "
        "measured centroids' own error (measured vs true pixel through the map)"
    )
    return out


def _rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a 3 x 3 rotation matrix (small angles exact enough)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotation).as_rotvec()
