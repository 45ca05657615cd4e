"""The results section ``sky``: the one contract the report (and a study or a comparison)
reads. Dataclasses with units in the field names, a schema version, to/from JSON.

Lines (`LINES`): ``calibrated`` (this station's pixel -> direction map), ``classic`` (pinhole,
the config's nominal focal length, the array centre), ``self_calibrated`` (tetra3rs
`calibrate_camera` fitted on the even-indexed sky frames). Pooled figures are over the
held-out (odd-indexed) frames, where all three lines are scored on the same stars.

`SCHEMA_VERSION` 1: the section has always carried it (``schema_version``, the dataclass's last
field). `from_json` reads a section without one as version 1 and refuses a newer one with
`ResultsSchemaTooNew` (`procedures.results_schema`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from procedures.results_schema import schema_version
from station.errors import RunFileError
from station.report.rundata import CalibrationCheck

SCHEMA_VERSION = 1
LINES = ("calibrated", "classic", "self_calibrated")


@dataclass
class AttitudeSigma:
    """1-sigma attitude from the fit (arcsec): per cross-boresight axis, and roll."""

    cross_boresight_arcsec: float | None = None
    roll_arcsec: float | None = None


@dataclass
class FrameFigures:
    """One sky frame. Line-keyed dicts hold None where a line was not scored on this frame."""

    index: int
    file: str
    time_utc: str
    status: str  # "scored" or "skipped"
    reason: str = ""
    held_out: bool = False
    detected: int = 0
    saturated: int = 0
    left_out_edge: int = 0
    left_out_blended: int = 0
    centroided: int = 0
    identified: int = 0
    solver_rmse_arcsec: float | None = None
    solver_matches: int = 0
    residual_rms_arcsec: dict[str, float | None] = field(default_factory=dict)
    eq13_rad: dict[str, float | None] = field(default_factory=dict)
    eq14_j: dict[str, dict[str, float] | None] = field(default_factory=dict)
    attitude_sigma_arcsec: dict[str, AttitudeSigma] = field(default_factory=dict)
    truth: dict[str, Any] | None = None


@dataclass
class SkyResults:
    """The section ``sky`` (docs/results.md, "Sky check")."""

    images: int
    identified: int
    skipped: list[dict[str, str]]
    saturated_stars: int
    residual_rms_arcsec: dict[str, float | None]
    eq13_rad: dict[str, float | None]
    eq14_j: dict[str, dict[str, float] | None]
    attitude_sigma_arcsec: dict[str, AttitudeSigma]
    stated_direction_sigma_arcsec: dict[str, float | None]
    coverage_within_1_sigma: float | None
    scoring: dict[str, Any]
    all_frames: dict[str, Any]
    places: dict[str, Any]
    radial_trend: dict[str, Any]
    camera_export: dict[str, Any]
    calibration: dict[str, Any]
    database: dict[str, Any]
    frames: list[FrameFigures]
    truth: dict[str, Any] | None = None
    schema_version: int = SCHEMA_VERSION

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SkyResults:
        """Read a stored section; `ResultsSchemaTooNew` when a newer station wrote it, a
        `KeyError` or `TypeError` when it is not this layout."""
        version = schema_version("sky", data, SCHEMA_VERSION)
        names = {f.name for f in fields(cls)}
        values = {k: v for k, v in data.items() if k in names}
        values["schema_version"] = version
        values["attitude_sigma_arcsec"] = _sigmas(data["attitude_sigma_arcsec"])
        values["frames"] = [
            FrameFigures(**{**f, "attitude_sigma_arcsec": _sigmas(f["attitude_sigma_arcsec"])})
            for f in data["frames"]
        ]
        return cls(**values)


def _sigmas(table: dict[str, Any]) -> dict[str, AttitudeSigma]:
    return {k: AttitudeSigma(**v) for k, v in table.items()}


def calibration_check(section: dict[str, Any]) -> CalibrationCheck | None:
    """The section read as the check of its calibration run, which the report of that run lists
    beside it: the run the calibration came from and the pooled residual RMS of each line
    (arcsec). None when the section is not this layout, or a newer station wrote it (a sky check
    is extra evidence: the calibration's report is written without it)."""
    try:
        results = SkyResults.from_json(section)
    except (RunFileError, KeyError, TypeError):  # ResultsSchemaTooNew is a RunFileError
        return None
    return CalibrationCheck(str(results.calibration.get("run") or ""), results.residual_rms_arcsec)
