"""The results section ``distortion``: the one contract the report, sign-off, study, compare and
the sky check read. Dataclasses with units in the field names, a schema version, to/from JSON
(docs/results.md).

`from_json` is lenient, as the report must be with a half-written or hand-edited run: a missing
key or a value of the wrong JSON type reads as None (or an empty table), never as an error.
`to_json` writes the section key for key as the analysis always has; a field marked optional is
left out when None (the rotation-method keys without roll circles, `truth` without a simulator).

Schema 1 is the layout every run so far holds. `DistortionResults.to_json` writes it as
``schema_version``; `from_json` reads a section without one (the runs analysed before the
key was written, the same keys otherwise) as schema 1 and refuses a newer one with
`ResultsSchemaTooNew` (`procedures.results_schema`).
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, get_args, get_origin

from procedures.results_schema import SCHEMA_KEY, schema_version

SCHEMA_VERSION = 1
LINES = ("classic", "calibrated")  # the vector sets compared: pinhole LMS, the camera model


def _optional() -> Any:
    """A field left out of the JSON when None."""
    return field(default=None, metadata={"optional": True})


def _key(name: str) -> Any:
    """A field stored under JSON key `name` (the field name adds the unit)."""
    return field(default=None, metadata={"key": name})


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _read(kind: Any, value: Any) -> Any:
    """`value` as type `kind` (lenient: None where it does not fit)."""
    if value is None:
        return None
    origin, args = get_origin(kind), get_args(kind)
    if origin in (types.UnionType, typing.Union):
        inner = [a for a in args if a is not type(None)]
        return _read(inner[0], value) if len(inner) == 1 else value
    if kind is Any:
        return value
    if isinstance(kind, type) and issubclass(kind, Record):
        return kind.from_json(value) if isinstance(value, dict) else None
    if kind is float:
        return value if _is_number(value) else None
    if kind is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else None
    if kind in (str, bool):
        return value if isinstance(value, kind) else None
    if origin is list:
        return list(value) if isinstance(value, list) else None
    if origin is dict:
        if not isinstance(value, dict):
            return None
        item = args[1] if args else Any
        return {str(k): _read(item, v) for k, v in value.items()}
    return value


def _write(value: Any) -> Any:
    if isinstance(value, Record):
        return value.to_json()
    if isinstance(value, dict):
        return {k: _write(v) for k, v in value.items()}
    return value


class Record:
    """A dataclass read from and written to a JSON object, field by field (see module)."""

    _hints: ClassVar[dict[type, dict[str, Any]]] = {}

    @classmethod
    def _types(cls) -> dict[str, Any]:
        if cls not in Record._hints:
            Record._hints[cls] = typing.get_type_hints(cls)
        return Record._hints[cls]

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Any:
        """The record of JSON object `data` (lenient: see the module docstring)."""
        hints = cls._types()
        values = {}
        for f in fields(cls):  # type: ignore[arg-type]
            key = f.metadata.get("key", f.name)
            values[f.name] = _read(hints[f.name], data.get(key))
        return cls(**values)

    def to_json(self) -> dict[str, Any]:
        """The JSON object, key for key as the analysis writes it."""
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if value is None and f.metadata.get("optional"):
                continue
            out[f.metadata.get("key", f.name)] = _write(value)
        return out


@dataclass
class Region(Record):
    """A pixel region: x and y ranges [low, high], px."""

    x_px: list[float] | None = _key("x")
    y_px: list[float] | None = _key("y")


@dataclass
class DirectionMap(Record):
    """The pixel -> direction map (the identified product) and where its grid is stored."""

    frame: str | None = None  # "sensor" or "platform"
    frame_meaning: str | None = None
    grid: str | None = None  # results/direction_map.npz
    grid_nodes_per_side: int | None = None
    holdout_rms_px: float | None = None
    holdout_angle_rad: float | None = None
    validity_region_px: Region | None = None


@dataclass
class ModelScore(Record):
    """One candidate camera model: its hold-out and in-sample RMS, or why it was dropped."""

    holdout_rms_px: float | None = _optional()
    holdout_sigma_px: float | None = _optional()
    residual_rms_px: float | None = _optional()
    n_params: int | None = _optional()
    status: str | None = None


@dataclass
class AngleSet(Record):
    """He et al. eq. 14 over the pairs i < j: signed and absolute (arcsec), number of pairs."""

    signed: float | None = None
    absolute: float | None = None
    pairs: int | None = None


@dataclass
class Estimate(Record):
    """One classic focal-length / principal-point estimator (LMS, EKF; raw or corrected)."""

    focal_mm: float | None = None
    focal_sigma_mm: float | None = None
    principal_point_px: list[float] | None = None
    converged: bool | None = None
    pixel_sigma_px: float | None = None


@dataclass
class NoiseRecord(Record):
    """The pixel noise model the centroids used (ADU, e-/ADU) and where each term came from."""

    read_noise_adu: float | None = None
    gain_e_per_adu: float | None = None
    bias_adu: float | None = None
    source: dict[str, str] | None = None


@dataclass
class Uncertainty(Record):
    """The budgets (`station.analysis.uncertainty.budgets_dict`, by quantity), the equipment
    and the warnings."""

    method: str | None = None
    budgets: dict[str, dict[str, Any]] | None = None
    equipment: dict[str, Any] | None = None
    warnings: list[str] | None = None

    def budget(self, quantity: str) -> dict[str, Any]:
        """The budget of `quantity` as stored ({} if none)."""
        value = (self.budgets or {}).get(quantity)
        return value if isinstance(value, dict) else {}

    def combined_u(self, quantity: str) -> float | None:
        """Combined standard uncertainty u_c of `quantity`, in its unit (None if none)."""
        value = self.budget(quantity).get("combined_standard_uncertainty")
        return float(value) if _is_number(value) else None


@dataclass
class Truth(Record):
    """The simulator's truth the run recorded, and the estimate's errors against it."""

    focal_mm: float | None = None
    principal_point_px: list[float] | None = None
    mounting_misalignment_deg: list[float] | None = None
    focal_error_um: float | None = None
    focal_error_sigmas: float | None = None
    principal_point_error_px: list[float] | None = None
    principal_point_error_sigmas: list[float] | None = None
    principal_point_error_uncertainties: list[float] | None = None
    focal_error_uncertainties: float | None = None
    classic_focal_error_um: float | None = None


@dataclass
class DistortionResults(Record):
    """The section ``distortion`` (docs/results.md, "Distortion"), in the analysis's order."""

    direction_map: DirectionMap | None = None
    principal_point_identified: bool | None = None
    principal_point_identification: str | None = None
    focal_gauge_dependent: bool | None = None
    focal_identification: str | None = None
    gauge_invariant: list[str] | None = None
    identifiability: dict[str, Any] | None = None
    model_selection_spread: dict[str, Any] | None = None
    mounting_prior: dict[str, Any] | None = None
    model: str | None = None
    algorithm: str | None = None
    focal_mm: float | None = None
    focal_sigma_mm: float | None = None
    principal_point_px: list[float] | None = None
    principal_point_sigma_px: list[float] | None = None
    misalignment_deg: list[float] | None = None
    residual_rms_px: float | None = None
    holdout_rms_px: float | None = None
    models: dict[str, ModelScore] | None = None
    models_dropped: dict[str, str] | None = None
    model_selection: dict[str, Any] | None = None
    fixed_parameters: dict[str, str] | None = None
    angular_distance_classic_rad: float | None = None
    angular_distance_calibrated_rad: float | None = None
    angle_set_deviation: dict[str, AngleSet] | None = None
    quest_attitude_scatter_rad: dict[str, float] | None = None
    angular_distance_pairs: str | None = None
    vector_metrics_points: str | None = None
    angular_distance_holdout_rad: dict[str, float] | None = None
    angle_set_deviation_holdout: dict[str, AngleSet] | None = None
    quest_attitude_scatter_holdout_rad: dict[str, float] | None = None
    estimators: dict[str, Estimate] | None = None
    validity_region_px: Region | None = None
    points: int | None = None
    points_rejected: int | None = None
    centroid_sigma_px: float | None = None
    point_sigma_px: float | None = None
    references: dict[str, Any] | None = None
    noise_model: NoiseRecord | None = None
    # the rotation method (roll circles), absent without them
    principal_point_rotation_px: list[float] | None = _optional()
    principal_point_rotation_sigma_px: list[float] | None = _optional()
    roll_centre_px: list[float] | None = _optional()
    roll_centre_sigma_px: list[float] | None = _optional()
    roll_centre_method_bias_px: list[float] | None = _optional()
    roll_centre_uncertainty_px: list[float] | None = _optional()
    roll_centre_predicted_px: list[float] | None = _optional()
    roll_centre_difference_px: list[float] | None = _optional()
    principal_point_difference_px: list[float] | None = _optional()
    uncertainty: Uncertainty | None = None
    focal_uncertainty_mm: float | None = None
    principal_point_uncertainty_px: list[float] | None = None
    truth: Truth | None = _optional()

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> DistortionResults:
        """Read a stored section; `ResultsSchemaTooNew` when a newer station wrote it."""
        schema_version("distortion", data, SCHEMA_VERSION)
        return super().from_json(data)

    def to_json(self) -> dict[str, Any]:
        """The section as results.json holds it, with its schema version."""
        return {**super().to_json(), SCHEMA_KEY: SCHEMA_VERSION}

    @property
    def budgets(self) -> Uncertainty:
        """The uncertainty budgets (empty when none were recorded)."""
        return self.uncertainty or Uncertainty()

    def model_score(self) -> ModelScore:
        """The chosen model's row of `models` (empty if absent)."""
        return (self.models or {}).get(self.model or "") or ModelScore()


def finite(value: Any) -> float | None:
    """`value` as a finite float, else None."""
    return float(value) if _is_number(value) and math.isfinite(value) else None


def read_section(results: dict[str, Any]) -> DistortionResults | None:
    """The ``distortion`` section of a run's results.json, None if absent or failed."""
    section = results.get("distortion")
    if not isinstance(section, dict) or "error" in section:
        return None
    return DistortionResults.from_json(section)
