"""What the sky check takes from a distortion (calibration) run: its sensor, centroid
algorithm, references, the pixel -> direction map with a stated uncertainty per pixel, and the
tetra3rs camera model exported from that map."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import RectBivariateSpline

from procedures.centroiding import bench_optics
from station.analysis import geometry
from station.analysis.centroid import NoiseModel
from station.analysis.centroiders import ALGORITHMS
from station.analysis.field_epsf import FieldCentroiders, field_h_of_pixels
from station.analysis.tetra3_export import ARCSEC_PER_RAD, Tetra3Export, fit_tetra3_model
from station.config import BenchConfig
from station.errors import AnalysisError, RunFileError
from station.runfile import Run

CALIBRATION_FILE = "calibration.json"
MAP_FILE = "results/direction_map.npz"


class DirectionMap:
    """Pixel -> unit direction from the calibration's grid (``results/direction_map.npz``):
    the tangent-plane coordinates ``s_x / s_z``, ``s_y / s_z`` interpolated bicubically, in the
    map's frame (sensor or platform; the attitude absorbs the difference)."""

    def __init__(self, x_px: np.ndarray, y_px: np.ndarray, directions: np.ndarray) -> None:
        d = np.asarray(directions, float)
        self.x_px, self.y_px, self.directions = np.asarray(x_px), np.asarray(y_px), d
        self._tx = RectBivariateSpline(y_px, x_px, d[..., 0] / d[..., 2], kx=3, ky=3)
        self._ty = RectBivariateSpline(y_px, x_px, d[..., 1] / d[..., 2], kx=3, ky=3)

    def __call__(self, pixels: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(np.asarray(pixels, float))
        tx = self._tx(p[:, 1], p[:, 0], grid=False)
        ty = self._ty(p[:, 1], p[:, 0], grid=False)
        v = np.column_stack([tx, ty, np.ones(len(p))])
        return v / np.linalg.norm(v, axis=1, keepdims=True)


@dataclass
class Calibration:
    """The calibration run as the sky check uses it. Units: px, mm, arcsec."""

    path: Path
    config: BenchConfig
    data: dict[str, Any]
    section: dict[str, Any]
    direction_map: DirectionMap
    map_frame: str
    algorithm: str
    window_px: int
    centroiders: FieldCentroiders
    gain_e_per_adu: float
    read_noise_adu: float
    export: Tetra3Export
    export_source: str

    @property
    def width_px(self) -> int:
        return self.config.sensor.width_px

    @property
    def height_px(self) -> int:
        return self.config.sensor.height_px

    @property
    def plate_scale_arcsec_px(self) -> float:
        return self.config.sensor.pixel_pitch_um * 1e-3 / self.data["focal_mm"] * ARCSEC_PER_RAD

    def map_sigma_arcsec(self, pixels: np.ndarray) -> np.ndarray:
        """Stated 1-sigma uncertainty (arcsec, per image axis) of the map's direction at each
        pixel [n, 2]: the map budget's combined uncertainty (fit covariance through the map over
        the validity region, RMS displacement) split over two axes, plus the plate-scale error
        (the focal length's combined uncertainty, whose budget holds the model-selection
        spread) times the field radius. The
        principal point's uncertainty moves every direction alike to first order: the attitude
        absorbs it, so it is not counted."""
        u_map_px = _budget_u(self.data, "distortion_map_rms_px")
        split = self.data.get("parameter_split") or {}
        spread = split.get("model_selection_spread") or {}
        u_f = split.get("focal_uncertainty_mm")  # its budget holds the model-selection spread
        if not isinstance(u_f, (int, float)):
            u_f = np.hypot(
                float(self.data.get("focal_sigma_mm") or 0.0),
                _first_number(spread, ("focal_mm_beyond_noise",)),
            )
        focal = self.data["focal_mm"]
        centre = np.array(self.data["principal_point_px"])
        radius = np.linalg.norm(np.atleast_2d(pixels) - centre, axis=1)
        scale_px = radius * float(u_f) / focal
        per_axis_px = np.hypot(u_map_px / np.sqrt(2.0), scale_px / np.sqrt(2.0))
        return per_axis_px * self.plate_scale_arcsec_px

    def centroider_for(self, pixels: np.ndarray):
        """The calibration's centroider at each star's field position."""
        h = field_h_of_pixels(np.atleast_2d(pixels), self.width_px, self.height_px)
        return [self.centroiders(hk) for hk in h]

    def noise_model(self) -> NoiseModel:
        """Pixel noise of the dark-subtracted windows the centroiders were built with."""
        return NoiseModel(self.read_noise_adu, self.gain_e_per_adu, 0.0)


def _budget_u(data: dict[str, Any], name: str) -> float:
    budgets = (data.get("uncertainty") or {}).get("budgets") or {}
    value = (budgets.get(name) or {}).get("combined_standard_uncertainty")
    return float(value) if isinstance(value, (int, float)) else 0.0


def _first_number(table: dict[str, Any], keys: tuple[str, ...]) -> float:
    for key in keys:
        value = table.get(key)
        if isinstance(value, list) and value:
            value = max(abs(float(v)) for v in value)
        if isinstance(value, (int, float)):
            return abs(float(value))
    return 0.0


def sensor_frame_map(directions: np.ndarray, frame: str, misalignment_deg) -> np.ndarray:
    """The map's directions [.., 3] in the fitted split's sensor frame (a platform-frame map is
    turned back by the fitted misalignment: ``w_sensor = w_platform @ R``)."""
    if frame != "platform":
        return directions
    rotation = geometry.rotation_uvw(*misalignment_deg)
    return directions @ rotation


def export_tetra3(data: dict[str, Any], grid: dict[str, np.ndarray], config) -> Tetra3Export:
    """The tetra3rs camera model of a calibration (`calibration.json` data and its map grid)."""
    frame = data.get("direction_map", {}).get("frame", "sensor")
    directions = sensor_frame_map(grid["directions"], frame, data["model"]["misalignment_deg"])
    pitch_mm = config.sensor.pixel_pitch_um * 1e-3
    return fit_tetra3_model(
        grid["x_px"],
        grid["y_px"],
        directions,
        focal_px=data["focal_mm"] / pitch_mm,
        principal_point_px=np.asarray(data["principal_point_px"]),
        width_px=config.sensor.width_px,
        height_px=config.sensor.height_px,
        region_px=data.get("validity_region_px"),
    )


def load_calibration(path: str | Path, read_noise_adu: float | None = None) -> Calibration:
    """Read a distortion run for the sky check; `RunFileError` naming the file if it has no
    calibration.json or direction map. The centroiders' pixel noise is that of dark-subtracted
    sky windows: `read_noise_adu` (the sky darks' temporal scatter; None: the calibration's),
    the calibration's gain (single sky frames have no photon transfer), bias 0."""
    from procedures.distortion import Distortion
    from procedures.distortion.analysis import load_references
    from procedures.distortion.results import NoiseRecord, read_section

    run_dir = Path(path)
    cal_file = run_dir / CALIBRATION_FILE
    if not cal_file.is_file():
        raise RunFileError(
            f"{cal_file}: no calibration.json; pass the run directory of a finished "
            "`station run distortion` (re-run `station analyze` on it if its analysis failed)"
        )
    try:
        data = json.loads(cal_file.read_text(encoding="utf-8"))
        run = Run.open(run_dir)
        with np.load(run_dir / MAP_FILE, allow_pickle=False) as npz:
            grid = {k: np.asarray(npz[k]) for k in ("x_px", "y_px", "directions")}
    except (OSError, ValueError, KeyError) as exc:
        raise RunFileError(
            f"{cal_file} or {MAP_FILE} unreadable ({exc}); re-analyse the run"
        ) from exc
    section = read_section(run.read_results())
    if section is None:
        raise RunFileError(f"{run_dir}: its distortion analysis failed; re-run `station analyze`")
    config = run.bench_config()
    proc = Distortion.from_param_values(run.params)
    if ALGORITHMS[proc.algorithm].needs_reference:
        roles = ("locate", "dark", "grid")
        references = load_references(
            proc,
            [s for s in run.steps() if s.meta.get("role") in roles],
            bench_optics(config),
            config.sensor.width_px,
            config.sensor.height_px,
        )
    else:  # the algorithm needs no reference ePSF (its centroider is the same over the field)
        references = [(np.zeros(2), None)]
    noise = section.noise_model or NoiseRecord()
    gain = float(noise.gain_e_per_adu or 1.0)
    read = float(noise.read_noise_adu or 1.0) if read_noise_adu is None else read_noise_adu
    mode = proc.reference.field_mode
    centroiders = FieldCentroiders(
        proc.algorithm, bench_optics(config), references, NoiseModel(read, gain, 0.0), mode
    )
    if "tetra3rs" in data and "unavailable" not in data["tetra3rs"]:
        export, source = Tetra3Export.from_dict(data["tetra3rs"]), "calibration.json"
    else:
        export, source = export_tetra3(data, grid, config), "fitted here to the direction map"
    frame = data.get("direction_map", {}).get("frame", "sensor")
    if grid["directions"].shape[:2] != (len(grid["y_px"]), len(grid["x_px"])):
        raise AnalysisError(f"{MAP_FILE}: grid shape does not match its axes")
    return Calibration(
        path=run_dir,
        config=config,
        data=data,
        section=section,
        direction_map=DirectionMap(grid["x_px"], grid["y_px"], grid["directions"]),
        map_frame=frame,
        algorithm=proc.algorithm,
        window_px=int(proc.window_px),
        centroiders=centroiders,
        gain_e_per_adu=gain,
        read_noise_adu=read,
        export=export,
        export_source=source,
    )


def tetra3_camera(export: Tetra3Export):
    """The `tetra3rs.CameraModel` of an export."""
    import tetra3rs

    dist = export.distortion
    if dist["model"] == "polynomial":
        distortion = tetra3rs.PolynomialDistortion(
            dist["order"], dist["scale"], dist["a"], dist["b"], dist["ap"], dist["bp"]
        )
    else:
        distortion = tetra3rs.RadialDistortion(
            k1=dist["k1"], k2=dist["k2"], k3=dist["k3"], p1=dist["p1"], p2=dist["p2"]
        )
    return tetra3rs.CameraModel(
        focal_length_px=export.focal_length_px,
        image_width=export.image_width,
        image_height=export.image_height,
        crpix=list(export.crpix),
        distortion=distortion,
    )


def pinhole_camera(focal_px: float, width_px: int, height_px: int):
    """A tetra3rs pinhole at the array centre."""
    import tetra3rs

    return tetra3rs.CameraModel(
        focal_length_px=focal_px, image_width=width_px, image_height=height_px
    )


def tanplane_directions(camera, centred_xy: np.ndarray) -> np.ndarray:
    """Unit directions [n, 3] in the station's sensor convention of pixels about the image
    centre [n, 2] through a tetra3rs camera model (its frame turned half a turn: (-xi, -eta, 1))."""
    out = np.empty((len(centred_xy), 3))
    for k, (x, y) in enumerate(np.asarray(centred_xy, float)):
        xi, eta = camera.pixel_to_tanplane(float(x), float(y))
        out[k] = (-xi, -eta, 1.0)
    return out / np.linalg.norm(out, axis=1, keepdims=True)
