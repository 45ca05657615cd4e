"""Places (aberration, refraction) against their known sizes, and the results contract's
JSON round trip; `station sky` on the command line refuses bad input with a message."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from procedures.sky.places import Site, apparent_directions, refraction_variation_arcsec
from procedures.sky.results import (
    SCHEMA_VERSION,
    AttitudeSigma,
    FrameFigures,
    SkyResults,
    calibration_check,
)
from station.app.cli import main
from station.errors import ResultsSchemaTooNew, RunFileError

ARCSEC = 180 / np.pi * 3600


def _sep_arcsec(a, b):
    return (
        np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))) * 3600
    )


def test_annual_aberration_is_at_most_21_arcsec_and_absent_when_not_rendered():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(200, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    apparent = apparent_directions(v, "2026-03-20T12:00:00Z", True, None)
    sep = _sep_arcsec(v, apparent)
    # 20.5 arcsec aberration (v/c) plus light deflection far from the Sun (< 0.03 arcsec
    # beyond 20 deg), minus parallax-free geocentre effects
    assert 15.0 < sep.max() < 20.9
    assert np.array_equal(apparent_directions(v, "2026-03-20T12:00:00Z", False, None), v)


def test_refraction_with_a_site_lifts_stars_by_about_a_minute_at_45_deg():
    """A star at 45 deg altitude: the AltAz direction with refraction vs without (Bennett:
    ~58 arcsec at 1010 hPa, 10 C)."""
    import astropy.units as u
    from astropy.coordinates import AltAz, EarthLocation, SkyCoord
    from astropy.time import Time

    site = Site(48.0, 11.0, 500.0, 1010.0, 10.0)
    t = Time("2026-03-20T22:00:00", scale="utc")
    where = EarthLocation.from_geodetic(site.lon_deg, site.lat_deg, site.height_m)
    star = SkyCoord(alt=45 * u.deg, az=120 * u.deg, frame=AltAz(obstime=t, location=where))
    icrs = star.icrs.cartesian.xyz.value[None, :]
    refracted = apparent_directions(icrs, "2026-03-20T22:00:00Z", True, site)
    altitude = np.degrees(np.arcsin(refracted[0, 2]))
    lift_arcsec = (altitude - 45.0) * 3600
    assert 50.0 < lift_arcsec < 66.0
    assert refraction_variation_arcsec(45.0, 10.0) == pytest.approx(
        60 * (1 / np.tan(np.radians(35 + 7.31 / 39.4)) - 1 / np.tan(np.radians(55 + 7.31 / 59.4)))
    )


def test_results_round_trip_through_json():
    frame = FrameFigures(0, "sky/0.fits", "2026-01-01T00:00:00Z", "scored", identified=12,
                         attitude_sigma_arcsec={"calibrated": AttitudeSigma(0.1, 0.9)})  # fmt: skip
    results = SkyResults(1, 1, [], 0, {"calibrated": 1.0}, {"calibrated": 1e-6},
                         {"calibrated": {"signed": 0.0, "absolute": 0.1}},
                         {"calibrated": AttitudeSigma(0.1, 0.9)}, {"median": 0.2}, 0.68, {}, {},
                         {}, {}, {}, {}, {}, [frame])  # fmt: skip
    data = results.to_json()
    assert data["schema_version"] == SCHEMA_VERSION
    assert SkyResults.from_json(data) == results
    assert SkyResults.from_json(data).to_json() == data
    # a section without the key is version 1
    old = {k: v for k, v in data.items() if k != "schema_version"}
    assert SkyResults.from_json(old) == results
    newer = {**data, "schema_version": SCHEMA_VERSION + 1}
    with pytest.raises(ResultsSchemaTooNew, match="newer station.*upgrade"):
        SkyResults.from_json(newer)
    for bad in (0, "1", True):
        with pytest.raises(RunFileError, match="not a schema version"):
            SkyResults.from_json({**data, "schema_version": bad})
    # as the check beside a calibration: read, and left out when a newer station wrote it
    assert calibration_check(data).residual_rms_arcsec == {"calibrated": 1.0}
    assert calibration_check(newer) is None


def test_cli_refuses_a_calibration_without_calibration_json(tmp_path):
    (tmp_path / "frames").mkdir()
    (tmp_path / "cal").mkdir()
    result = CliRunner().invoke(
        main,
        [
            "sky",
            str(tmp_path / "frames"),
            "--calibration",
            str(tmp_path / "cal"),
            "--out",
            str(tmp_path / "out"),
        ],  # fmt: skip
    )
    assert result.exit_code == 1
    assert "calibration.json" in result.output and "Traceback" not in result.output
