"""Peer benchmark: station camera models against OpenCV's calibrateCamera, plus He et al. targets.

Control points come from the simulator's forward model (`sim_backend.geometry`, He et al. 2011
sensor: 17 deg field, 2336 px, f = 51.5 mm, 31 x 31 stage poses, mounting misalignment
(0.05, -0.03, 0.2) deg, 0.2 px centroid noise). Each seed splits the points 70/30 into fit and
held-out sets.

How OpenCV is fed: the collimated star is at infinity, so each nominal direction s (sensor frame,
no misalignment) is turned into OpenCV's camera frame (-s_x, -s_y, s_z) and placed as object
point d_i * s at a random depth d_i in [1, 10] (non-coplanar, so one view is allowed with
CALIB_USE_INTRINSIC_GUESS). With zero translation every depth projects to the same pixel; the
spread of depths makes the view's translation observable (parallax), so calibrateCamera, which
cannot hold the extrinsics fixed, finds t ~ 0 and its rotation plays the mounting misalignment.
(With all points at one distance D, the free translation t_z trades against f: f came out
0.5-7 mm off for D = 1e6..1e12, the held-out RMS unchanged.) Intrinsic guess: f = 51 mm,
principal point at the array centre; fx = fy (CALIB_FIX_ASPECT_RATIO). Two OpenCV variants:
the standard (k1, k2, p1, p2, k3) model and the rational + thin-prism model (k1..k6, p1, p2,
s1..s4). Held-out pixels are predicted with cv2.projectPoints.

Distortions: "brown" = He et al. eq. 8 without p3 (exactly OpenCV's model family) and
"outside" = the same plus a 1 px trefoil field (x - i y)^3 that neither family contains.

Run: ``.venv/bin/python bench/calibration_peer.py [--seeds 5]``. Prints tables and JSON lines.
"""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np

from sim_backend.geometry import (
    CameraTruth,
    DistortionSpec,
    project,
    ring_images_px,
    star_direction_sensor,
)
from station.analysis import geometry
from station.analysis.camera_fit import fit_camera_model
from station.analysis.camera_models import SensorGeometry
from station.analysis.focal_estimators import ekf_focal, lms_focal
from station.analysis.principal_point import fit_concentric_circles

F_MM, N_PX = 51.5, 2336
PITCH_UM = 2 * F_MM * np.tan(np.radians(8.5)) / N_PX * 1e3
MISALIGNMENT_DEG = (0.05, -0.03, 0.2)
SENSOR = SensorGeometry(PITCH_UM, N_PX, N_PX, 51.0)  # focal length: the fits' start
SIGMA_PX = 0.2
BROWN = DistortionSpec(k1=2.0e-5, k2=2.9e-9, k3=1.0e-14, p1=-1.2e-5, p2=-1.0e-5, p3=0.0)
HE = DistortionSpec(k1=2.0e-5, k2=2.9e-9, k3=1.0e-14, p1=-1.2e-5, p2=-1.0e-5, p3=-1.0e-8)
STATION_MODELS = (
    ("pinhole", "pinhole", {}),
    ("brown", "brown", {"fit_p3": False}),
    ("polynomial3", "polynomial", {"order": 3}),
    ("polynomial5", "polynomial", {"order": 5}),
    ("zernike", "zernike", {}),
    ("partition", "partition", {"fit_p3": False}),
)
OPENCV_MODELS = (
    ("opencv-5", cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_ASPECT_RATIO),
    (
        "opencv-rational-prism",
        cv2.CALIB_USE_INTRINSIC_GUESS
        | cv2.CALIB_FIX_ASPECT_RATIO
        | cv2.CALIB_RATIONAL_MODEL
        | cv2.CALIB_THIN_PRISM_MODEL,
    ),
)


def control_points(truth: CameraTruth, trefoil_px: float = 0.0, grid: int = 31):
    """Nominal directions [n, 3] and true pixels [n, 2] on a grid of stage poses."""
    half = ((truth.width_px - 1) / 2 - 20.0) * truth.pitch_mm
    gx, gy = np.meshgrid(np.linspace(-half, half, grid), np.linspace(-half, half, grid))
    ideal = np.column_stack([gx.ravel(), gy.ravel()])
    wanted = np.column_stack([-ideal, np.full(len(ideal), truth.focal_mm)])
    wanted /= np.linalg.norm(wanted, axis=1, keepdims=True)
    poses = [{"U": u, "V": v} for u, v, _ in geometry.pose_for_direction(wanted)]
    s_true = np.array([star_direction_sensor(p, MISALIGNMENT_DEG) for p in poses])
    s_nom = np.array([star_direction_sensor(p) for p in poses])
    pixels = np.column_stack(project(s_true, truth))
    if trefoil_px:
        x_mm, y_mm = (-truth.focal_mm * s_true[:, k] / s_true[:, 2] for k in (0, 1))
        norm_mm = 0.5 * np.hypot(truth.width_px, truth.height_px) * truth.pitch_mm
        tre = trefoil_px * (x_mm - 1j * y_mm) ** 3 / norm_mm**3
        pixels = pixels + np.column_stack([tre.real, tre.imag])
    return s_nom, pixels


def opencv_fit(s_train, px_train, s_test, flags, seed):
    """calibrateCamera on one view of object points along the directions; held-out pixels, f mm."""
    depth = np.random.default_rng(seed).uniform(1.0, 10.0, len(s_train))
    obj = (geometry.to_opencv_frame(s_train) * depth[:, None]).astype(np.float32)
    k0 = np.array(
        [
            [51.0 / (PITCH_UM * 1e-3), 0, (N_PX - 1) / 2],
            [0, 51.0 / (PITCH_UM * 1e-3), (N_PX - 1) / 2],
            [0, 0, 1],
        ]
    )
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    _, k, dist, rvecs, tvecs = cv2.calibrateCamera(
        [obj], [px_train.astype(np.float32)], (N_PX, N_PX), k0, None, flags=flags, criteria=crit
    )
    obj_test = geometry.to_opencv_frame(s_test)
    pred, _ = cv2.projectPoints(obj_test, rvecs[0], tvecs[0], k, dist)
    return pred.reshape(-1, 2), k[0, 0] * PITCH_UM * 1e-3


def run_peer(seeds: int) -> list[dict]:
    rows = []
    for family, truth, trefoil in (
        ("brown", CameraTruth(F_MM, PITCH_UM, N_PX, N_PX, (3.5, 2.0), BROWN), 0.0),
        ("outside", CameraTruth(F_MM, PITCH_UM, N_PX, N_PX, (3.5, 2.0), BROWN), 1.0),
    ):
        s_nom, pixels = control_points(truth, trefoil)
        results: dict[str, list[tuple[float, float]]] = {}
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            meas = pixels + rng.normal(0.0, SIGMA_PX, pixels.shape)
            test = rng.permutation(len(meas)) < 0.3 * len(meas)
            train = ~test
            for label, name, opts in STATION_MODELS:
                fit = fit_camera_model(
                    name,
                    s_nom[train],
                    meas[train],
                    SENSOR,
                    **opts,
                )
                res = fit.project_nominal(s_nom[test]) - meas[test]
                results.setdefault(label, []).append(
                    (float(np.sqrt(np.mean(res**2))), (fit.focal_mm - F_MM) * 1e3)
                )
            for label, flags in OPENCV_MODELS:
                pred, focal = opencv_fit(s_nom[train], meas[train], s_nom[test], flags, seed)
                res = pred - meas[test]
                results.setdefault(label, []).append(
                    (float(np.sqrt(np.mean(res**2))), (focal - F_MM) * 1e3)
                )
        for label, vals in results.items():
            arr = np.array(vals)
            rows.append(
                {
                    "distortion": family,
                    "model": label,
                    "heldout_rms_px": float(arr[:, 0].mean()),
                    "focal_abs_error_um_median": float(np.median(np.abs(arr[:, 1]))),
                    "focal_error_um_mean": float(arr[:, 1].mean()),
                }
            )
    return rows


def run_he_targets(seeds: int) -> dict:
    """He et al. section 5 numbers: ideal, classic and distortion-first LMS/EKF; ring centre."""
    truth = CameraTruth(F_MM, PITCH_UM, N_PX, N_PX, (3.5, 2.0), HE)
    ideal_truth = CameraTruth(F_MM, PITCH_UM, N_PX, N_PX, (3.5, 2.0))
    centre = geometry.array_centre_px(N_PX, N_PX)
    s_id, px_id = control_points(ideal_truth)
    out = {
        "ideal_lms_f_mm": lms_focal(px_id, s_id, SENSOR).focal_mm,
        "ideal_ekf_f_mm": ekf_focal(px_id, s_id, SENSOR).focal_mm,
    }
    s_nom, pixels = control_points(truth)
    meas = pixels + np.random.default_rng(0).normal(0.0, SIGMA_PX, pixels.shape)
    for label, fn in (("lms", lms_focal), ("ekf", ekf_focal)):
        est = fn(meas, s_nom, SENSOR)
        out[f"classic_{label}_f_mm"] = est.focal_mm
        out[f"classic_{label}_pp_offset_px"] = (est.principal_point_px - centre).tolist()
    errs = []
    for seed in range(seeds):
        meas = pixels + np.random.default_rng(seed).normal(0.0, SIGMA_PX, pixels.shape)
        fit = fit_camera_model("brown", s_nom, meas, SENSOR)
        corr = fit.undistort(meas)
        pp = fit.principal_point_px
        row = [(fit.focal_mm - F_MM) * 1e3]
        for fn in (lms_focal, ekf_focal):
            est = fn(corr, s_nom, SENSOR, pp, fix_principal_point=True, max_pairs=100000)
            row.append((est.focal_mm - F_MM) * 1e3)
        errs.append(row)
    errs = np.abs(np.array(errs))
    out["distortion_first_seeds"] = seeds
    out["median_abs_focal_error_um_joint_fit"] = float(np.median(errs[:, 0]))
    out["median_abs_focal_error_um_lms"] = float(np.median(errs[:, 1]))
    out["median_abs_focal_error_um_ekf"] = float(np.median(errs[:, 2]))
    rng = np.random.default_rng(7)
    ideal = ring_images_px(truth, F_MM, np.arange(10.0, 201.0, 10.0), 72)
    rings = [px + rng.normal(0.0, SIGMA_PX, px.shape) for px in ideal]
    ring = fit_concentric_circles(rings)
    out["ring_pp_offset_px"] = (ring.centre_px - centre).tolist()
    out["ring_pp_sigma_px"] = ring.centre_sigma_px.tolist()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="noise seeds per case")
    args = parser.parse_args()
    rows = run_peer(args.seeds)
    print(
        f"{'distortion':<10} {'model':<22} {'held-out RMS px':>16} {'|df| median um':>15} "
        f"{'df mean um':>11}"
    )
    for r in rows:
        print(
            f"{r['distortion']:<10} {r['model']:<22} {r['heldout_rms_px']:>16.4f} "
            f"{r['focal_abs_error_um_median']:>15.2f} {r['focal_error_um_mean']:>11.2f}"
        )
    print(json.dumps({"bench": "calibration_peer", "seeds": args.seeds, "rows": rows}))
    he = run_he_targets(max(args.seeds, 20))
    print(
        "He et al. 2011 targets (paper: ideal 51.4928/51.4975 mm, classic 51.5820/51.5813 mm, "
        "distortion-first 3.1/2.2 um, ring centre (3.4939, 1.9970) px):"
    )
    for key, val in he.items():
        print(f"  {key}: {val}")
    print(json.dumps({"bench": "he2011_targets", **he}))


if __name__ == "__main__":
    main()
