"""The sky check: the calibration scored on night-sky frames (simulated or real) of real
catalog fields, identified by tetra3rs, with the attitude each line of camera model gives.

A sky run has no bench plan: its frames come from a folder (`station sky`,
`station.app.sky_check`), stored as the run's steps (one ``sky`` step per frame, one ``dark``
step), so `station analyze` and `station report` treat it as any other run.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import Any, ClassVar

from procedures.base import Param, Procedure
from procedures.bench_protocol import Bench
from station.errors import ConfigError
from station.report.signoff import LimitSpec, as_float

from . import report, results
from .analysis import analyze_sky


def _calibrated_rms(section: dict[str, Any]):
    rms = section.get("residual_rms_arcsec") or {}
    yield "sky residual RMS (calibrated, held-out frames)", as_float(rms.get("calibrated")), ""


def _versus_self(section: dict[str, Any]):
    rms = section.get("residual_rms_arcsec") or {}
    own, sky = as_float(rms.get("calibrated")), as_float(rms.get("self_calibrated"))
    ratio = None if own is None or not sky else own / sky
    yield "sky residual RMS, calibrated / self-calibrated", ratio, "<= 1: the lab beats the sky"


class Sky(Procedure):
    """The calibration checked on sky frames (issue 21, He et al. 2011 eq. 13/14 and QUEST)."""

    name = "sky"
    title = "Sky check: the calibration on star fields"
    mounts: ClassVar[tuple[str, ...]] = ("sensor",)
    roles = {"sky": ("file", "time_utc"), "dark": ()}
    report_arrays = ("sky_stars",)
    report_section = staticmethod(report.sky_section)
    calibration_check = staticmethod(results.calibration_check)
    acceptance_limits = {
        "sky_residual_rms_max_arcsec": LimitSpec("arcsec", _calibrated_rms),
        "sky_calibrated_over_self_max": LimitSpec("", _versus_self),
    }
    # quantities a study or a comparison reads: name -> (path in the section, unit)
    study_quantities: ClassVar[dict[str, tuple[tuple[str, ...], str]]] = {
        "residual_rms_calibrated_arcsec": (("residual_rms_arcsec", "calibrated"), "arcsec"),
        "residual_rms_classic_arcsec": (("residual_rms_arcsec", "classic"), "arcsec"),
        "residual_rms_self_calibrated_arcsec": (
            ("residual_rms_arcsec", "self_calibrated"),
            "arcsec",
        ),
        "eq13_calibrated_rad": (("eq13_rad", "calibrated"), "rad"),
        "coverage_within_1_sigma": (("coverage_within_1_sigma",), ""),
    }

    calibration = Param(
        "", help="distortion run directory whose calibration.json is checked", stage="analysis"
    )
    truth = Param(
        "", help="truth.json of simulated frames (scored in `truth`); empty: none", stage="analysis"
    )
    max_magnitude = Param(
        6.5, minimum=2.0, maximum=9.0, unit="mag", help="catalog limit (G)", stage="analysis"
    )
    threshold_sigma = Param(
        5.0, minimum=2.0, maximum=50.0, help="detection threshold, sigma", stage="analysis"
    )
    site = Param(
        "",
        help="LAT,LON,H_M (deg, deg, m) of a ground site; empty: no refraction",
        stage="analysis",
    )
    pressure_hpa = Param(0.0, minimum=0.0, maximum=1100.0, unit="hPa", stage="analysis")
    temperature_c = Param(10.0, minimum=-80.0, maximum=60.0, unit="degC", stage="analysis")
    cache_dir = Param(
        "", help="solver database cache; empty: ~/.cache/star-calibration-station", stage="analysis"
    )

    def plan(self, bench: Bench) -> Generator:
        raise ConfigError(
            [
                "sky: the sky check has no bench plan; "
                "run `station sky FRAMES_DIR --calibration RUN`"
            ],
            source="procedure sky",
        )
        yield  # pragma: no cover - a generator by shape

    def analyze(self, run) -> dict[str, Any]:
        return analyze_sky(self, run)
