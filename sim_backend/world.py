"""The simulated bench's world state: where the star falls on the detector, now.

`SimWorld` owns the simulator clock, the stage and collimator emulators (which the
real drivers talk to over a pseudo-terminal and a loopback Modbus port) and the
optical/detector models. The simulated camera asks it, at each exposure, where the
spot is (from the stage emulator's *actual* pose, including its positioning error)
and how bright it is (from the collimator emulator's shutter and lamp state).

Nothing here imports `station.analysis`: this is the independent forward model.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass

import numpy as np

from drivers.collimator_registers import RegisterMap
from sim_backend.clock import SimClock
from sim_backend.collimator_emulator import CollimatorEmulator
from sim_backend.detector import Detector, DetectorSpec
from sim_backend.geometry import (
    CameraTruth,
    DistortionSpec,
    distort_mm,
    field_position,
    lens_spec,
    lens_truth,
    project,
    star_direction_sensor,
)
from sim_backend.optics import OpticsSpec, blackbody_photons_per_nm, sampled_band
from sim_backend.spot import PixelSpec, SpotRenderer
from sim_backend.stage_emulator import StageEmulator
from station.errors import ConfigError


@dataclass(frozen=True)
class SpotState:
    """Where the star image is at one instant (sensor pixels, pixel centres at integers)."""

    x_px: float
    y_px: float
    field: tuple[float, float]
    defocus_mm: float


class SimWorld:
    """World state shared by the simulated devices of one bench (built from a BenchConfig)."""

    def __init__(self, config) -> None:
        sim = config.sim
        sensor = config.sensor
        self.config = config
        self.seed = int(sim.seed)
        self.clock = SimClock(config.bench.time_scale)
        self.mount = config.bench.mount
        self._step = 0
        self._lock = threading.Lock()

        self.stage = StageEmulator(
            self.clock,
            limits={axis: tuple(lim) for axis, lim in config.stage.limits.items()},
            velocity_mm_s=sim.stage.velocity_mm_s,
            velocity_deg_s=sim.stage.velocity_deg_s,
            settle_s=sim.stage.settle_s,
            resolution_mm=sim.stage.resolution_um * 1e-3,
            resolution_deg=math.degrees(sim.stage.resolution_urad * 1e-6),
            accuracy_mm=sim.stage.accuracy_um * 1e-3,
            accuracy_deg=math.degrees(sim.stage.accuracy_urad * 1e-6),
            seed=self.seed,
        )
        registers = config.collimator.registers
        self.collimator = CollimatorEmulator(
            self.clock,
            register_map=RegisterMap.from_dict(registers) if registers else None,
            warmup_s=sim.collimator.warmup_s,
            settle_time_constant_s=sim.collimator.settle_time_constant_s,
            drift_fraction=sim.collimator.drift_fraction,
            seed=self.seed,
        )

        opt = sim.optics
        wavelengths_nm, weights = _true_light(config)
        self.optics = OpticsSpec(
            f_number=opt.f_number or sensor.f_number,
            wavelengths_nm=wavelengths_nm,
            weights=weights,
            zernike_waves_rms=opt.noll_terms(),
            obscuration=opt.obscuration,
            field_zernike_waves_rms=opt.noll_terms(field_dependent=True),
            field_zernike_power=opt.noll_field_powers(),
            spider_vanes=opt.spider_vanes,
            spider_width=opt.spider_width,
            spider_angle_deg=opt.spider_angle_deg,
            apodisation_edge_amplitude=opt.apodisation_edge_amplitude,
            jitter_rms_px=tuple(opt.jitter_rms_px),
        )
        det = sim.detector
        response_map = None
        if det.response_map_file is not None:
            try:
                response_map = np.load(det.response_map_file, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise ConfigError(
                    [
                        f"sim.detector.response_map_file: cannot read {det.response_map_file!r} "
                        f"({exc}); give a .npy file of an [n, n] float array"
                    ],
                    source="SimWorld",
                ) from exc
        self.pixel = PixelSpec(
            pitch_um=det.pixel_pitch_um or sensor.pixel_pitch_um,
            fill_factor=1.0 if response_map is not None else det.fill_factor or sensor.fill_factor,
            response_map=response_map,
            response_gradient_per_px=tuple(det.response_gradient_per_px),
            diffusion_sigma_px=det.diffusion_sigma_px,
        )
        self.renderer = SpotRenderer(
            self.optics, self.pixel, defocus_waves_per_mm=opt.defocus_waves_per_mm
        )
        detector_keys = (
            "quantum_efficiency",
            "read_noise_e",
            "dark_current_e_per_s",
            "bias_adu",
            "gain_e_per_adu",
            "full_well_e",
            "prnu_rms",
            "noise",
            "nonlinearity_per_e",
        )
        self.detector = Detector(
            DetectorSpec(**{k: getattr(det, k) for k in detector_keys}, bit_depth=sensor.bit_depth),
            sensor.width_px,
            sensor.height_px,
            self.seed,
        )
        geo = sim.geometry
        self.camera_truth = CameraTruth(
            focal_mm=geo.focal_length_mm or sensor.focal_length_mm,
            pitch_um=self.pixel.pitch_um,
            width_px=sensor.width_px,
            height_px=sensor.height_px,
            principal_offset_px=tuple(geo.principal_offset_px),
            distortion=DistortionSpec(**geo.distortion.model_dump()),
            lens=lens_spec(geo, sensor.width_px, sensor.height_px),
        )
        self.misalignment_deg = tuple(geo.mounting_misalignment_deg)
        home = geo.spot_home_px
        if home is None:
            home = ((sensor.width_px - 1) / 2.0, (sensor.height_px - 1) / 2.0)
        self.spot_home_px = (float(home[0]), float(home[1]))
        angle = math.radians(geo.stage_to_detector_rotation_deg)
        self._stage_to_detector = geo.stage_to_detector_scale * np.array(
            [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
        )
        self.periodic_error_mm = sim.stage.periodic_error_um * 1e-3
        self.periodic_error_period_mm = sim.stage.periodic_error_period_um * 1e-3
        self.star_flux_e_per_s = sim.source.star_flux_e_per_s
        self.background_e_per_s_per_px = sim.source.background_e_per_s_per_px
        self.background_gradient = tuple(sim.source.background_gradient_e_per_s_per_px2)

    # ------------------------------------------------------------ lifecycle

    def start(self) -> tuple[str, int]:
        """Start both emulators: returns (stage pty path, collimator Modbus TCP port)."""
        stage_path = self.stage.serve_pty()
        modbus_port = self.collimator.serve_tcp(0)
        return stage_path, modbus_port

    def stop(self) -> None:
        self.stage.stop()
        self.collimator.stop()

    # ------------------------------------------------------------ state

    @property
    def step(self) -> int:
        return self._step

    def set_step(self, step: int) -> None:
        """Key the simulator's randomness to procedure step `step` (see docs/architecture.md)."""
        with self._lock:
            self._step = int(step)
        self.stage.set_step(step)

    def spot_state(self, t_sim: float | None = None) -> SpotState:
        """True position of the star image at simulated time `t_sim` (default now)."""
        pose = self.stage.actual_pose(t_sim)
        if self.mount == "detector":
            pitch_mm = self.pixel.pitch_um * 1e-3
            # The detector moves with the stage, so the spot moves the other way.
            move_mm = np.array([pose.get("X", 0.0), pose.get("Y", 0.0)])
            if self.periodic_error_mm > 0.0:  # position-dependent (encoder, screw) error
                phase = 2.0 * np.pi * move_mm / self.periodic_error_period_mm
                move_mm = move_mm + self.periodic_error_mm * np.sin(phase)
            move_px = -move_mm / pitch_mm
            dx, dy = self._stage_to_detector @ move_px
            return SpotState(
                x_px=self.spot_home_px[0] + float(dx),
                y_px=self.spot_home_px[1] + float(dy),
                field=(0.0, 0.0),
                defocus_mm=float(pose.get("Z", 0.0)),
            )
        direction = star_direction_sensor(pose, self.misalignment_deg)
        x_px, y_px = project(direction, self.camera_truth)
        hx, hy = field_position(direction, self.camera_truth)
        return SpotState(
            x_px=float(np.asarray(x_px)),
            y_px=float(np.asarray(y_px)),
            field=(float(np.asarray(hx)), float(np.asarray(hy))),
            defocus_mm=0.0,
        )

    def spot_at_pixel(self, x_px: float, y_px: float, defocus_mm: float = 0.0) -> SpotState:
        """The star image with its chief ray at sensor pixel (x_px, y_px), as `spot_state` would
        give it for a pose that puts it there: on the sensor mount its field is that of the
        ideal image point (distortion inverted by fixed-point iteration, to 1e-12 mm); on the
        detector mount the field is the axis and `defocus_mm` is the stage Z (mm)."""
        if self.mount == "detector":
            return SpotState(float(x_px), float(y_px), (0.0, 0.0), float(defocus_mm))
        if defocus_mm != 0.0:
            raise ConfigError(
                [f"defocus {defocus_mm} mm: translations do not defocus a sensor-mount bench"],
                "sim",
                'Leave the defocus at 0 on a sensor mount (bench.mount = "sensor").',
            )
        t = self.camera_truth
        cx, cy = t.principal_point_px
        xd_mm, yd_mm = (x_px - cx) * t.pitch_mm, (y_px - cy) * t.pitch_mm
        x_mm, y_mm = xd_mm, yd_mm
        for _ in range(100):
            ex_mm, ey_mm = distort_mm(x_mm, y_mm, t.distortion)
            ex_mm, ey_mm = float(ex_mm) - xd_mm, float(ey_mm) - yd_mm
            if max(abs(ex_mm), abs(ey_mm)) < 1e-12:
                break
            x_mm, y_mm = x_mm - ex_mm, y_mm - ey_mm
        else:
            raise ConfigError(
                [f"star at ({x_px}, {y_px}) px: the simulated distortion does not invert there"],
                "sim",
                "Place the star nearer the principal point.",
            )
        half_w_mm, half_h_mm = 0.5 * t.width_px * t.pitch_mm, 0.5 * t.height_px * t.pitch_mm
        return SpotState(float(x_px), float(y_px), (x_mm / half_w_mm, y_mm / half_h_mm), 0.0)

    def background_e_per_s(self, roi: tuple[int, int, int, int]) -> float | np.ndarray:
        """Background (stray light) e-/s per pixel in `roi`: the uniform level, plus the
        gradient (e-/s/px per px) about the spot home, clipped at 0 ([rows, cols] if set)."""
        gx, gy = self.background_gradient
        if gx == 0.0 and gy == 0.0:
            return self.background_e_per_s_per_px
        col0, row0, width, height = roi
        rows, cols = np.mgrid[row0 : row0 + height, col0 : col0 + width]
        level = (
            self.background_e_per_s_per_px
            + gx * (cols - self.spot_home_px[0])
            + gy * (rows - self.spot_home_px[1])
        )
        return np.maximum(level, 0.0)

    def truth(self) -> dict:
        """The simulator's truth, for scoring results (never used by procedures' plans)."""
        t = self.camera_truth
        return {
            "mount": self.mount,
            "focal_mm": t.focal_mm,
            "pitch_um": t.pitch_um,
            "principal_point_px": list(t.principal_point_px),
            "principal_offset_px": list(t.principal_offset_px),
            "distortion": dataclasses.asdict(t.distortion),
            "mounting_misalignment_deg": list(self.misalignment_deg),
            "spot_home_px": list(self.spot_home_px),
            "stage_to_detector": self._stage_to_detector.tolist(),
            **lens_truth(t, self.misalignment_deg),
            "stage_periodic_error_um": self.periodic_error_mm * 1e3,
            "stage_periodic_error_period_um": self.periodic_error_period_mm * 1e3,
            "optics": self._optics_truth(),
        }

    def _optics_truth(self) -> dict:
        """The light, lens, pixel and detector the frames were rendered with."""
        o, p, sensor = self.optics, self.pixel, self.config.sensor
        offset = self.renderer.spot_centroid_offset_px()
        return {
            "f_number": o.f_number,
            "wavelengths_nm": list(o.wavelengths_nm),
            "weights": [w / sum(o.weights) for w in o.weights],
            "mean_wavelength_nm": sum(w * lam for w, lam in zip(o.weights, o.wavelengths_nm))
            / sum(o.weights),
            "zernike_waves_rms": {str(j): c for j, c in sorted(o.zernike_waves_rms.items())},
            "field_zernike_waves_rms": {
                str(j): c for j, c in sorted(o.field_zernike_waves_rms.items())
            },
            "obscuration": o.obscuration,
            "spider_vanes": o.spider_vanes,
            "spider_width": o.spider_width,
            "spider_angle_deg": o.spider_angle_deg,
            "apodisation_edge_amplitude": o.apodisation_edge_amplitude,
            "jitter_rms_px": list(o.jitter_rms_px),
            "pitch_um": p.pitch_um,
            "fill_factor": p.fill_factor,
            "response_map_file": self.config.sim.detector.response_map_file,
            "response_gradient_per_px": list(p.response_gradient_per_px),
            "diffusion_sigma_px": p.diffusion_sigma_px,
            "nonlinearity_per_e": self.detector.spec.nonlinearity_per_e,
            "background_gradient_e_per_s_per_px2": list(self.background_gradient),
            "spot_centroid_offset_px": [float(offset[0]), float(offset[1])],
            "differs_from_sensor": sorted(
                key
                for key, told, true in (
                    ("f_number", sensor.f_number, o.f_number),
                    ("pixel_pitch_um", sensor.pixel_pitch_um, p.pitch_um),
                    ("fill_factor", sensor.fill_factor, p.fill_factor),
                    ("light", sensor.wavelengths_nm(), (o.wavelengths_nm, o.weights)),
                )
                if told != true
            ),
        }


def _true_light(config) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(wavelengths nm, weights) the frames are rendered with: a continuous [sim.source]
    spectrum (x the QE curve), else [sim.optics] wavelength_nm / band, else [sensor]'s."""
    source, optics, qe = config.sim.source, config.sim.optics, config.sim.detector.qe_curve
    qe_table = tuple(tuple(row) for row in qe) if qe is not None else None
    if source.spectrum == "flat":
        return sampled_band(
            source.spectrum_range(), source.spectrum_step_nm, np.ones_like, qe_table
        )
    if source.spectrum == "blackbody":
        t_k = source.temperature_k
        return sampled_band(
            source.spectrum_range(),
            source.spectrum_step_nm,
            lambda nm: blackbody_photons_per_nm(nm, t_k),
            qe_table,
        )
    if source.spectrum == "table":
        table = np.asarray(sorted(source.spectrum_table), dtype=np.float64)
        return sampled_band(
            source.spectrum_range(),
            source.spectrum_step_nm,
            lambda nm: np.interp(nm, table[:, 0], table[:, 1]),
            qe_table,
        )
    if optics.wavelength_nm is not None:
        return (float(optics.wavelength_nm),), (1.0,)
    if optics.band is not None:
        return (
            tuple(line.wavelength_nm for line in optics.band),
            tuple(line.weight for line in optics.band),
        )
    return config.sensor.wavelengths_nm()
