"""Where the sensor sees a catalog star: the reference directions of the attitude fit.

- Real frames: annual aberration (and light deflection) from the frame's UTC time, as the
  direction in astropy's GCRS at that time (geocentric; diurnal aberration, < 0.32 arcsec,
  needs the site). With a site and the weather: the apparent AltAz direction with refraction
  (astropy's AltAz with pressure, temperature; 50 % humidity, 0.6 um), which adds diurnal
  aberration; the attitude is then camera w.r.t. the local horizon frame.
- Simulated frames rendered at catalog places (the simulator's ``aberration = false``):
  the ICRS direction at the frame's epoch (proper motion only).
Directions are unit vectors [n, 3]; every frame is fitted in its own reference frame (the
attitude absorbs any rotation common to a frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0


@dataclass(frozen=True)
class Site:
    """Observing site (deg, deg, m) and weather (hPa, deg C)."""

    lat_deg: float
    lon_deg: float
    height_m: float
    pressure_hpa: float
    temperature_c: float


def julian_year(time_utc: str) -> float:
    """Julian epoch (years) of an ISO UTC time."""
    from astropy.time import Time

    return float(Time(time_utc, scale="utc").jyear)


def apparent_directions(
    icrs: np.ndarray, time_utc: str, aberration: bool, site: Site | None
) -> np.ndarray:
    """Reference unit vectors [n, 3] of ICRS directions `icrs` [n, 3] as the frame saw them."""
    if not aberration:
        return np.asarray(icrs, float)
    import astropy.units as u
    from astropy.coordinates import GCRS, ICRS, AltAz, EarthLocation
    from astropy.time import Time

    t = Time(time_utc, scale="utc")
    v = np.asarray(icrs, float)
    ra = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360.0
    dec = np.degrees(np.arcsin(np.clip(v[:, 2] / np.linalg.norm(v, axis=1), -1.0, 1.0)))
    coords = ICRS(ra=ra * u.deg, dec=dec * u.deg)
    if site is None:
        out = coords.transform_to(GCRS(obstime=t))
    else:
        location = EarthLocation.from_geodetic(site.lon_deg, site.lat_deg, site.height_m)
        frame = AltAz(
            obstime=t,
            location=location,
            pressure=site.pressure_hpa * u.hPa,
            temperature=site.temperature_c * u.deg_C,
            relative_humidity=0.5,
            obswl=0.6 * u.um,
        )
        out = coords.transform_to(frame)
    xyz = np.asarray(out.cartesian.xyz.value, float).T
    return xyz / np.linalg.norm(xyz, axis=1, keepdims=True)


def refraction_variation_arcsec(altitude_deg: float, half_field_deg: float) -> float:
    """Spread of atmospheric refraction across a field (arcsec) at `altitude_deg` of the
    boresight: the refraction at the field's lower edge minus that at its upper edge (Bennett's
    formula at 1010 hPa, 10 deg C); the part the attitude cannot absorb is this differential."""

    def bennett_arcmin(alt_deg: float) -> float:
        alt = max(alt_deg, 1.0)
        return 1.0 / np.tan(np.radians(alt + 7.31 / (alt + 4.4)))

    low, high = altitude_deg - half_field_deg, altitude_deg + half_field_deg
    return float((bennett_arcmin(low) - bennett_arcmin(high)) * 60.0)
