"""The bench config: one TOML file describes a bench.

`load_config(path)` parses and validates a file before anything is touched. Every
problem (unknown key, wrong type, out-of-range or missing value) is collected into
one `ConfigError` listing each problem with its key path, e.g.
``sensor.pixel_pitch_um: must be > 0, got -3``. Loading never raises anything else.

Every key, its unit and default is documented in docs/config.md. Units are in the
key names (`_um`, `_mm`, `_deg`, `_s`, `_px`, `_e` electrons, `_adu`).
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from collections.abc import Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, Literal

import tomli_w
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from station.configs import resolve_config_path, shipped_names
from station.errors import ConfigError

AXIS = Literal["X", "Y", "Z", "U", "V", "W"]
Sign = Literal[-1, 1]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
IsoDate = Annotated[str, Field(pattern=r"^\d{4}-\d{2}-\d{2}$")]  # YYYY-MM-DD


class _Section(BaseModel):
    """Strict base: unknown keys are errors, ints are not silently taken for strings."""

    model_config = ConfigDict(extra="forbid", strict=False, frozen=True)


# ---------------------------------------------------------------- station and sensor


class StationSection(_Section):
    name: str = "bench"
    operator: str = ""
    notes: str = ""


class BandLine(_Section):
    wavelength_nm: Positive
    weight: Positive


class SensorSection(_Section):
    name: str = "sensor"
    serial_number: str = ""
    pixel_pitch_um: Positive
    width_px: Annotated[int, Field(gt=0, le=65536)]
    height_px: Annotated[int, Field(gt=0, le=65536)]
    fill_factor: Annotated[float, Field(gt=0, le=1)] = 1.0
    focal_length_mm: Positive
    f_number: Positive
    wavelength_nm: Positive | None = None
    band: list[BandLine] | None = None
    bit_depth: Annotated[int, Field(ge=8, le=16)] = 12

    @model_validator(mode="after")
    def _one_wavelength_spec(self) -> SensorSection:
        if (self.wavelength_nm is None) == (self.band is None):
            raise ValueError("give exactly one of wavelength_nm or band")
        if self.band is not None and not self.band:
            raise ValueError("band must list at least one wavelength")
        return self

    def wavelengths_nm(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(wavelengths, weights) of the configured light, monochromatic or band."""
        if self.band is None:
            return (float(self.wavelength_nm),), (1.0,)
        return (
            tuple(line.wavelength_nm for line in self.band),
            tuple(line.weight for line in self.band),
        )

    @property
    def field_of_view_deg(self) -> tuple[float, float]:
        """Nominal full field of view (x, y) from pitch, size and nominal focal length."""
        half_x = self.width_px * self.pixel_pitch_um * 1e-3 / 2
        half_y = self.height_px * self.pixel_pitch_um * 1e-3 / 2
        return (
            2 * math.degrees(math.atan(half_x / self.focal_length_mm)),
            2 * math.degrees(math.atan(half_y / self.focal_length_mm)),
        )


class BenchSection(_Section):
    mount: Literal["detector", "sensor"]
    time_scale: Positive = 1.0
    settle_s: NonNegative = 0.1
    # operator-side specification: how well a mounted sensor's attitude on the platform is known
    # before calibration (1 sigma per axis, deg); None: not stated
    mounting_tolerance_deg: NonNegative | None = None


# ---------------------------------------------------------------- devices


class StageAxes(_Section):
    """How stage motion maps to spot motion on the detector (detector mount).

    The spot moves on the detector by ``sign * stage_move * 1000 / pitch_um`` pixels
    along the named stage axis (a detector moved +X sees the spot move -x: sign -1),
    then rotated by `rotation_deg` and multiplied by `scale`. Leave `rotation_deg`
    or `scale` unset (omit) to have the S-curve procedure fit them.
    """

    spot_x_axis: Literal["X", "Y"] = "X"
    spot_x_sign: Sign = -1
    spot_y_axis: Literal["X", "Y"] = "Y"
    spot_y_sign: Sign = -1
    rotation_deg: Finite | None = None
    scale: Positive | None = None
    focus_axis: Literal["Z"] = "Z"
    roll_axis: Literal["W"] = "W"

    @model_validator(mode="after")
    def _distinct_axes(self) -> StageAxes:
        if self.spot_x_axis == self.spot_y_axis:
            raise ValueError("spot_x_axis and spot_y_axis must be different stage axes")
        return self


def _default_limits() -> dict[str, tuple[float, float]]:
    return {
        "X": (-25.0, 25.0),
        "Y": (-25.0, 25.0),
        "Z": (-10.0, 10.0),
        "U": (-15.0, 15.0),
        "V": (-15.0, 15.0),
        "W": (-30.0, 30.0),
    }


class StageSection(_Section):
    backend: Literal["sim", "gcs"]
    port: str | None = None
    baudrate: Annotated[int, Field(gt=0)] = 115200
    timeout_s: Positive = 2.0
    move_timeout_s: Positive = 60.0
    velocity: Positive | None = None
    reference_on_connect: bool = True
    limits: dict[AXIS, tuple[Finite, Finite]] = Field(default_factory=_default_limits)
    axes: StageAxes = Field(default_factory=StageAxes)
    # operator-side specifications (the stage's data sheet, 1 sigma); None: not stated
    accuracy_um: NonNegative | None = None
    repeatability_um: NonNegative | None = None
    accuracy_urad: NonNegative | None = None
    repeatability_urad: NonNegative | None = None
    serial_number: str = ""
    calibration_date: IsoDate | None = None

    @field_validator("limits")
    @classmethod
    def _ordered_limits(cls, limits: dict[str, tuple[float, float]]):
        for axis, (lo, hi) in limits.items():
            if not lo < hi:
                raise ValueError(
                    f"limits.{axis}: lower limit must be below upper, got [{lo}, {hi}]"
                )
        return limits

    @model_validator(mode="after")
    def _port_for_real(self) -> StageSection:
        if self.backend == "gcs" and not self.port:
            raise ValueError(
                "backend 'gcs' needs port (a serial device like /dev/ttyUSB0 "
                "or socket://HOST:PORT for GCS over TCP)"
            )
        return self


class CollimatorSection(_Section):
    backend: Literal["sim", "modbus"]
    transport: Literal["tcp", "rtu"] = "tcp"
    host: str = "127.0.0.1"
    port: Annotated[int, Field(gt=0, lt=65536)] = 502
    serial_port: str | None = None
    baudrate: Annotated[int, Field(gt=0)] = 19200
    unit_id: Annotated[int, Field(ge=0, le=247)] = 1
    timeout_s: Positive = 1.0
    warmup_timeout_s: Positive = 120.0
    intensity: Annotated[float, Field(ge=0, le=1)] = 0.8
    registers: dict[str, Any] = Field(default_factory=dict)
    # operator-side specifications (the collimator's data sheet); None: not stated
    intensity_stability: NonNegative | None = None
    collimation_error_arcsec: NonNegative | None = None
    serial_number: str = ""
    calibration_date: IsoDate | None = None

    @model_validator(mode="after")
    def _serial_for_rtu(self) -> CollimatorSection:
        if self.backend == "modbus" and self.transport == "rtu" and not self.serial_port:
            raise ValueError("transport 'rtu' needs serial_port (e.g. /dev/ttyUSB1)")
        return self


class CameraSection(_Section):
    backend: Literal["sim", "opencv", "files", "pylon"]
    index: Annotated[int, Field(ge=0)] = 0
    directory: str | None = None
    serial: str | None = None
    user_name: str | None = None
    pixel_format: Literal["Mono10", "Mono12", "Mono14", "Mono16"] | None = None
    grab_timeout_s: Positive = 1.0
    exposure_ms: Positive = 10.0
    gain: Positive = 1.0
    window_px: Annotated[int, Field(ge=5, le=255)] = 15
    serial_number: str = ""
    calibration_date: IsoDate | None = None

    @model_validator(mode="after")
    def _directory_for_files(self) -> CameraSection:
        if self.backend == "files" and not self.directory:
            raise ValueError("backend 'files' needs directory (recorded frames + manifest.csv)")
        if self.serial and self.user_name:
            raise ValueError("give serial or user_name to choose the pylon camera, not both")
        return self


# ---------------------------------------------------------------- simulator truth


class SimOptics(_Section):
    """The simulated optics' truth: wavefront (Noll index -> waves RMS), pupil mask, jitter;
    `f_number` and `wavelength_nm` / `band` override `[sensor]` (what the operator was told)."""

    zernike_waves_rms: dict[str, Finite] = Field(default_factory=dict)
    field_zernike_waves_rms: dict[str, Finite] = Field(default_factory=dict)
    # exponent p of (h / h_edge)^p per field term; None or a term left out: 2 (quadratic)
    field_zernike_power: dict[str, Positive] | None = None
    obscuration: Annotated[float, Field(ge=0, lt=1)] = 0.0
    defocus_waves_per_mm: Finite = 0.0
    f_number: Positive | None = None
    wavelength_nm: Positive | None = None
    band: list[BandLine] | None = None
    spider_vanes: Annotated[int, Field(ge=0, le=16)] = 0
    spider_width: Annotated[float, Field(ge=0, lt=0.5)] = 0.0  # fraction of the pupil diameter
    spider_angle_deg: Finite = 0.0
    apodisation_edge_amplitude: Annotated[float, Field(gt=0, le=1)] = 1.0
    jitter_rms_px: tuple[NonNegative, NonNegative] = (0.0, 0.0)

    @model_validator(mode="after")
    def _at_most_one_light(self) -> SimOptics:
        if self.wavelength_nm is not None and self.band is not None:
            raise ValueError("give at most one of wavelength_nm or band")
        if self.band is not None and not self.band:
            raise ValueError("band must list at least one wavelength")
        return self

    @field_validator("zernike_waves_rms", "field_zernike_waves_rms")
    @classmethod
    def _noll_keys(cls, terms: dict[str, float]):
        for key in terms:
            if not key.isdigit() or not 1 <= int(key) <= 66:
                raise ValueError(f'key {key!r} must be a Noll index 1..66 (as a string, e.g. "4")')
        return terms

    @model_validator(mode="after")
    def _powers_of_field_terms(self) -> SimOptics:
        extra = sorted(set(self.field_zernike_power or {}) - set(self.field_zernike_waves_rms))
        if extra:
            raise ValueError(
                f"field_zernike_power: terms {extra} are not in field_zernike_waves_rms; "
                "give a power only for a field-dependent term"
            )
        return self

    def noll_terms(self, field_dependent: bool = False) -> dict[int, float]:
        terms = self.field_zernike_waves_rms if field_dependent else self.zernike_waves_rms
        return {int(k): float(v) for k, v in terms.items()}

    def noll_field_powers(self) -> dict[int, float]:
        """Field exponent of each field term that is not quadratic (Noll index -> power)."""
        return {int(k): float(v) for k, v in (self.field_zernike_power or {}).items()}


def _existing_file(value: str | None, info: ValidationInfo) -> str | None:
    """A file named in the config, resolved against the config file's folder (the working
    directory when the config is not read from a file); it must exist."""
    if value is None:
        return None
    base = Path((info.context or {}).get("base_dir", "."))
    path = (base / Path(value).expanduser()).resolve()
    if not path.is_file():
        raise ValueError(
            f"no such file {path} (a relative path is taken from the config file's folder, "
            "or from the working directory when the config is not read from a file)"
        )
    return str(path)


class SimDetector(_Section):
    quantum_efficiency: Annotated[float, Field(gt=0, le=1)] = 0.6
    read_noise_e: NonNegative = 5.0
    dark_current_e_per_s: NonNegative = 1.0
    bias_adu: NonNegative = 100.0
    gain_e_per_adu: Positive = 1.0
    full_well_e: Positive = 20000.0
    prnu_rms: Annotated[float, Field(ge=0, lt=0.5)] = 0.0
    noise: bool = True
    nonlinearity_per_e: Finite = 0.0  # collected charge e -> e + k e^2
    pixel_pitch_um: Positive | None = None  # overrides [sensor] in the simulation
    fill_factor: Annotated[float, Field(gt=0, le=1)] | None = None  # overrides [sensor]
    response_gradient_per_px: tuple[Finite, Finite] = (0.0, 0.0)
    response_map_file: str | None = None  # .npy [n, n] intra-pixel response, path as a map
    diffusion_sigma_px: NonNegative = 0.0
    qe_curve: list[tuple[Positive, NonNegative]] | None = None  # (nm, QE) of a spectrum

    @field_validator("response_map_file")
    @classmethod
    def _response_file(cls, value: str | None, info: ValidationInfo) -> str | None:
        return _existing_file(value, info)

    @model_validator(mode="after")
    def _map_or_square(self) -> SimDetector:
        if self.response_map_file is not None and (
            self.fill_factor is not None or any(self.response_gradient_per_px)
        ):
            raise ValueError(
                "response_map_file replaces the square active area: drop fill_factor and "
                "response_gradient_per_px (put them in the map)"
            )
        return self


class SimSource(_Section):
    """The simulated star: electrons per second in the spot at full intensity, its spectrum
    (``spectrum`` replaces the lines of [sensor] / [sim.optics]), and the background."""

    star_flux_e_per_s: Positive = 1.0e6
    background_e_per_s_per_px: NonNegative = 0.0
    background_gradient_e_per_s_per_px2: tuple[Finite, Finite] = (0.0, 0.0)  # about spot home
    spectrum: Literal["flat", "blackbody", "table"] | None = None
    temperature_k: Positive = 5800.0
    spectrum_table: list[tuple[Positive, NonNegative]] | None = None  # (nm, photons / nm)
    spectrum_range_nm: tuple[Positive, Positive] | None = None
    spectrum_step_nm: Annotated[float, Field(gt=0, le=20)] = 10.0

    @model_validator(mode="after")
    def _spectrum_complete(self) -> SimSource:
        if self.spectrum == "table" and not self.spectrum_table:
            raise ValueError('spectrum = "table" needs spectrum_table = [[nm, photons], ...]')
        if self.spectrum in ("flat", "blackbody") and self.spectrum_range_nm is None:
            raise ValueError(f'spectrum = "{self.spectrum}" needs spectrum_range_nm = [lo, hi]')
        if self.spectrum is None and (self.spectrum_table or self.spectrum_range_nm):
            raise ValueError("spectrum_table / spectrum_range_nm need spectrum = ...")
        return self

    def spectrum_range(self) -> tuple[float, float]:
        """Wavelength range (nm) of the continuous spectrum."""
        if self.spectrum_range_nm is not None:
            return self.spectrum_range_nm
        nm = [row[0] for row in self.spectrum_table or ()]
        return (min(nm), max(nm))


class Distortion(_Section):
    """He et al. eq. 8 coefficients, image coordinates in mm about the principal point."""

    k1: Finite = 0.0
    k2: Finite = 0.0
    k3: Finite = 0.0
    p1: Finite = 0.0
    p2: Finite = 0.0
    p3: Finite = 0.0


class ThinPrism(_Section):
    """OpenCV's thin-prism terms in mm about the axis point: dx = s1 r^2 + s2 r^4,
    dy = s3 r^2 + s4 r^4 (s1, s3 [mm^-1]; s2, s4 [mm^-3])."""

    s1: Finite = 0.0
    s2: Finite = 0.0
    s3: Finite = 0.0
    s4: Finite = 0.0


TiltAngle = Annotated[float, Field(ge=-10, le=10, allow_inf_nan=False)]


class SimGeometry(_Section):
    """The simulated lens and mount (docs/config.md). The keys beyond eq. 8 default to None
    (absent), so a config without them resolves, hashes and renders exactly as before them."""

    focal_length_mm: Positive | None = None  # default: the sensor's nominal focal length
    principal_offset_px: tuple[Finite, Finite] = (0.0, 0.0)
    distortion: Distortion = Field(default_factory=Distortion)
    mounting_misalignment_deg: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    spot_home_px: tuple[Finite, Finite] | None = None  # detector mount; default: array centre
    stage_to_detector_rotation_deg: Finite = 0.0
    stage_to_detector_scale: Positive = 1.0
    projection: Literal["pinhole", "equidistant", "stereographic"] | None = None  # None: pinhole
    projection_blend: Annotated[float, Field(ge=0, le=1)] | None = None  # None: 1
    thin_prism: ThinPrism | None = None
    radial_centre_offset_px: tuple[Finite, Finite] | None = None  # decentred element's axis
    detector_tilt_deg: tuple[TiltAngle, TiltAngle] | None = None  # OpenCV's (tau_x, tau_y)
    distortion_map: str | None = None  # .npz; a relative path resolves against the config's folder

    @field_validator("distortion_map")
    @classmethod
    def _map_file(cls, value: str | None, info: ValidationInfo) -> str | None:
        return _existing_file(value, info)

    @model_validator(mode="after")
    def _blend_needs_projection(self) -> SimGeometry:
        if self.projection_blend is not None and self.projection in (None, "pinhole"):
            raise ValueError(
                "projection_blend mixes the pinhole with another projection: set projection "
                '= "equidistant" or "stereographic", or remove projection_blend'
            )
        return self


class SimStage(_Section):
    accuracy_um: NonNegative = 0.06
    periodic_error_um: NonNegative = 0.0  # detector mount: X/Y error A sin(2 pi pos / period)
    periodic_error_period_um: Positive = 20.0
    accuracy_urad: NonNegative = 1.0
    resolution_um: Positive = 0.01
    resolution_urad: Positive = 0.01
    velocity_mm_s: Positive = 5.0
    velocity_deg_s: Positive = 2.0
    settle_s: NonNegative = 0.05


class SimCollimator(_Section):
    warmup_s: NonNegative = 30.0
    settle_time_constant_s: NonNegative = 0.2
    drift_fraction: Annotated[float, Field(ge=0, lt=0.5)] = 0.0  # slow relative output drift


class SimSky(_Section):
    """Night-sky frames of real catalog fields (`station sim sky`, docs/config.md): the star
    flux zero point (e-/s at Gaia G = 0, quantum efficiency included), the sky background
    (e-/s/px), exposure (ms), magnitude limit (G) and the margin rendered fainter (mag), the UTC
    range the frames are spread over, apparent places (annual aberration), the file format and
    the number of dark frames."""

    zero_point_e_per_s: Positive = 1.0e7
    background_e_per_s_per_px: NonNegative = 40.0
    exposure_ms: Positive = 100.0
    mag_limit: Annotated[float, Field(ge=-2, le=12, allow_inf_nan=False)] = 6.5
    faint_margin_mag: Annotated[float, Field(ge=0, le=3, allow_inf_nan=False)] = 1.5
    time_start_utc: str = "2026-01-01T00:00:00Z"  # ISO-8601 with its zone (Z: UTC)
    time_end_utc: str = "2027-01-01T00:00:00Z"
    aberration: bool = False
    format: Literal["fits", "npy"] = "fits"
    dark_frames: Annotated[int, Field(ge=0, le=100)] = 4

    @field_validator("time_start_utc", "time_end_utc")
    @classmethod
    def _iso_time(cls, value: str) -> str:
        try:
            parsed = datetime.fromisoformat(value)
        except ValueError:
            parsed = None
        if parsed is None or parsed.tzinfo is None:
            raise ValueError(
                f"{value!r} is not an ISO-8601 time with its zone; write e.g. "
                '"2026-01-01T00:00:00Z"'
            )
        return value

    @model_validator(mode="after")
    def _time_order(self) -> SimSky:
        start = datetime.fromisoformat(self.time_start_utc)
        end = datetime.fromisoformat(self.time_end_utc)
        if end < start:
            raise ValueError(
                f"time_end_utc {self.time_end_utc} is before time_start_utc {self.time_start_utc}"
            )
        return self


class SimSection(_Section):
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    optics: SimOptics = Field(default_factory=SimOptics)
    detector: SimDetector = Field(default_factory=SimDetector)
    source: SimSource = Field(default_factory=SimSource)
    geometry: SimGeometry = Field(default_factory=SimGeometry)
    stage: SimStage = Field(default_factory=SimStage)
    collimator: SimCollimator = Field(default_factory=SimCollimator)
    sky: SimSky | None = None  # None: the defaults (absent, so older configs hash as before)

    @model_validator(mode="after")
    def _one_light(self) -> SimSection:
        lines = self.optics.wavelength_nm is not None or self.optics.band is not None
        if self.source.spectrum is not None and lines:
            raise ValueError(
                "give the light either as [sim.source] spectrum or as [sim.optics] "
                "wavelength_nm / band, not both"
            )
        if self.detector.qe_curve is not None and self.source.spectrum is None:
            raise ValueError("[sim.detector] qe_curve weights a [sim.source] spectrum: set one")
        return self


class MountingSection(_Section):
    """The sensor's mounting attitude on the platform as measured outside the star data (e.g.
    theodolite on the alignment cube): (u, v, w) deg in the misalignment convention of the camera
    models, and its standard uncertainty per angle (arcsec). Used as a prior in the joint fit."""

    attitude_deg: tuple[Finite, Finite, Finite]
    uncertainty_arcsec: Positive


class BenchConfig(_Section):
    """A whole bench: sensor under test, mount, devices and (for `sim`) the simulator's truth."""

    station: StationSection = Field(default_factory=StationSection)
    sensor: SensorSection
    bench: BenchSection
    stage: StageSection
    collimator: CollimatorSection
    camera: CameraSection
    sim: SimSection | None = None
    mounting: MountingSection | None = None
    # pass/fail limits of the sign-off: key -> limit (> 0). The keys are those the installed
    # procedures declare (`acceptance_limits`); the core does not know them, so the application
    # hands them in (`load_config(..., acceptance_keys=...)`, `check_acceptance`).
    acceptance: dict[str, Positive] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _sim_truth_for_sim_devices(self) -> BenchConfig:
        simulated = [
            name
            for name, section in (
                ("stage", self.stage),
                ("collimator", self.collimator),
                ("camera", self.camera),
            )
            if section.backend == "sim"
        ]
        if simulated and self.sim is None:
            raise ValueError(f"{', '.join(simulated)} use backend 'sim': add a [sim] section")
        if self.camera.backend == "sim" and len(simulated) != 3:
            raise ValueError("the simulated camera needs the simulated stage and collimator")
        if self.camera.backend == "pylon" and len(simulated) == 1:
            raise ValueError(
                "a pylon camera on the simulated bench (pylon's emulator showing the simulated "
                "star) needs both the simulated stage and collimator"
            )
        if self.renders_through_pylon and self.camera.pixel_format not in (None, "Mono16"):
            raise ValueError(
                "camera.pixel_format: the simulated bench through pylon's emulator grabs Mono16 "
                f"(bit-exact frames), got {self.camera.pixel_format}; remove the key"
            )
        return self

    @property
    def renders_through_pylon(self) -> bool:
        """Simulated stage and collimator, frames rendered into pylon's camera emulator."""
        return self.camera.backend == "pylon" and self.stage.backend == "sim"

    @property
    def is_simulated(self) -> bool:
        return self.camera.backend == "sim"

    def to_toml(self) -> str:
        """The resolved config (defaults filled in) as TOML text."""
        return tomli_w.dumps(_drop_none(self.model_dump(mode="json")))

    def hash(self) -> str:
        """SHA-256 of the resolved config, first 16 hex digits."""
        return hashlib.sha256(self.to_toml().encode()).hexdigest()[:16]


def _drop_none(value: Any) -> Any:
    """TOML has no null: omit keys whose value is None."""
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_drop_none(v) for v in value]
    return value


# ---------------------------------------------------------------- loading


def _describe(error: dict[str, Any]) -> str:
    path = ".".join(str(p) for p in error["loc"] if not str(p).startswith("function-after"))
    message = error["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        message = message.removeprefix(prefix)
    message = (
        message.replace("Input should be greater than or equal to", "must be >=")
        .replace("Input should be greater than", "must be >")
        .replace("Input should be less than or equal to", "must be <=")
        .replace("Input should be less than", "must be <")
        .replace("Extra inputs are not permitted", "unknown key (see docs/config.md)")
        .replace("Field required", "missing required key")
    )
    if error["type"] not in ("missing", "extra_forbidden") and "input" in error:
        shown = repr(error["input"])
        if len(shown) > 60:
            shown = shown[:57] + "..."
        if not isinstance(error["input"], dict):
            message += f", got {shown}"
    return f"{path or '<top>'}: {message}"


def check_acceptance(
    config: BenchConfig, acceptance_keys: Mapping[str, Sequence[str]], source: str = "<config>"
) -> BenchConfig:
    """`config` with its ``[acceptance]`` checked against the declared limit keys.

    `acceptance_keys` maps each limit key the installed procedures declare to the names of the
    procedures that declare it, in the order they declare them. A key none declares is refused
    (`ConfigError` naming the known keys and their procedures). The table comes back in the
    declared order, so the resolved TOML (and its hash) does not depend on the file's order.
    """
    unknown = [key for key in config.acceptance if key not in acceptance_keys]
    if unknown:
        known = "; ".join(f"{key} ({', '.join(names)})" for key, names in acceptance_keys.items())
        raise ConfigError(
            [
                f"acceptance.{key}: no installed procedure declares this limit; "
                f"known limits: {known or 'none'}"
                for key in unknown
            ],
            source,
        )
    ordered = {key: config.acceptance[key] for key in acceptance_keys if key in config.acceptance}
    return config.model_copy(update={"acceptance": ordered})


def load_config_dict(
    data: Any,
    source: str = "<config>",
    base_dir: str | Path | None = None,
    acceptance_keys: Mapping[str, Sequence[str]] | None = None,
) -> BenchConfig:
    """Validate an already-parsed config mapping; relative file paths in it (the simulator's
    `distortion_map`) resolve against `base_dir` (default: the working directory).

    With `acceptance_keys` (see `check_acceptance`) the ``[acceptance]`` keys are checked too;
    without, they are taken as written (a stored run's config, read back as it was).
    """
    if not isinstance(data, dict):
        raise ConfigError(
            [f"<top>: must be a table of sections, got {type(data).__name__}"], source
        )
    context = {"base_dir": str(base_dir)} if base_dir is not None else None
    try:
        config = BenchConfig.model_validate(data, context=context)
    except ValidationError as exc:
        raise ConfigError([_describe(e) for e in exc.errors()], source) from None
    except (ValueError, TypeError, OverflowError) as exc:  # validator edge cases
        raise ConfigError([f"<top>: {exc}"], source) from None
    return config if acceptance_keys is None else check_acceptance(config, acceptance_keys, source)


def load_config_text(
    text: str,
    source: str = "<config>",
    base_dir: str | Path | None = None,
    acceptance_keys: Mapping[str, Sequence[str]] | None = None,
) -> BenchConfig:
    """Parse and validate TOML text (relative paths against `base_dir`, default the cwd)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"<toml>: not valid TOML: {exc}"], source) from None
    return load_config_dict(data, source, base_dir, acceptance_keys)


def load_config(
    path: str | Path, acceptance_keys: Mapping[str, Sequence[str]] | None = None
) -> BenchConfig:
    """Read, parse and validate a bench config file, or a shipped config by name
    (`acceptance_keys`: see `check_acceptance`)."""
    path = resolve_config_path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        shipped = ", ".join(shipped_names())
        problem = f"<file>: no such file {path} (or name a shipped config: {shipped})"
        raise ConfigError([problem], str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"<file>: cannot read {path}: {exc}"], str(path)) from None
    return load_config_text(text, str(path), path.parent, acceptance_keys)
