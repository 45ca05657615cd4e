"""`station sim sky`: catalog fields through the simulated sensor-mount bench (issue 21 part A).

The true pixels are checked against the simulator's own projection and against a brute-force
pass over the whole catalog, the rendered spots against the true pixels and the fluxes against
the magnitudes, proper motion and aberration against closed forms, the file layout against the
contract (docs/config.md, "Sky frames"), and the attitude convention against tetra3rs itself.
"""

from __future__ import annotations

import csv
import gc
import inspect
import json
import math
import weakref
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits
from click.testing import CliRunner

from sim_backend.geometry import project
from sim_backend.sky import (
    SENSOR_TO_CAMERA,
    SkySettings,
    SkySimulator,
    StarCatalog,
    apparent_places,
    bundled_catalog,
    julian_year,
    matrix_from_quaternion,
    places_at_epoch,
    quaternion_from_matrix,
    random_rotation,
    read_gaia_catalog,
    unit_vectors,
)
from sim_backend.sky_render import render_boxes
from sim_backend.world import SimWorld
from station.app.bench_config import load_bench_config
from station.app.cli import main
from station.app.sky_frames import sky_settings, write_sky_frames
from station.config import load_config, load_config_text
from station.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
SMALL = CONFIGS / "sim-sky-small.toml"
HE = CONFIGS / "sim-he2011.toml"
ARCSEC = math.radians(1.0 / 3600.0)


def _config(path: Path, noise: bool = True):
    text = path.read_text(encoding="utf-8")
    if not noise:
        assert "noise = true" in text
        text = text.replace("noise = true", "noise = false")
    return load_config_text(text, str(path), base_dir=path.parent)


@pytest.fixture(scope="module")
def small_sim() -> SkySimulator:
    config = _config(SMALL)
    settings, _ = sky_settings(config)
    return SkySimulator(SimWorld(config), settings, bundled_catalog(settings.render_mag))


@pytest.fixture(scope="module")
def quiet_sim() -> SkySimulator:
    """The small bench with the detector's noise off (expected values, rounded)."""
    config = _config(SMALL, noise=False)
    settings, _ = sky_settings(config)
    return SkySimulator(SimWorld(config), settings, bundled_catalog(settings.render_mag))


def _isolated(stars, radius_px: float) -> np.ndarray:
    """Stars on the array with no other rendered star within `radius_px`."""
    xy = np.stack([stars.x_px, stars.y_px], axis=-1)
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    return stars.on_sensor & (d.min(axis=1) > radius_px)


# ---------------------------------------------------------------- catalog


def test_bundled_catalog_places_and_missing_proper_motions():
    catalog = bundled_catalog(8.0)
    assert catalog.epoch_jyear == 2016.0
    assert len(catalog) > 50_000 and catalog.g_mag.max() <= 8.0
    assert (catalog.ids < 0).sum() > 50  # Hipparcos gap-fill stars of G < 4
    # gaia-catalog 0.1.2 holds BP/RP magnitudes in its proper-motion fields: Barnard's star
    raw = read_gaia_catalog(max_mag=8.3)
    if raw.proper_motions:
        pytest.skip("this gaia-catalog carries proper motions")
    assert not catalog.proper_motions and "BP/RP" in catalog.note
    assert np.all(catalog.pmra_mas_per_yr == 0.0) and np.all(catalog.pmdec_mas_per_yr == 0.0)
    barnard = np.flatnonzero(raw.ids == 4472832130942575872)
    assert barnard.size == 1
    assert raw.ra_deg[barnard[0]] == pytest.approx(269.4485, abs=1e-3)  # J2016.0 place


def test_reader_keeps_real_proper_motions(tmp_path: Path):
    """A catalog file whose fields are proper motions (either sign) keeps them."""
    rng = np.random.default_rng(5)
    n = 500
    records = np.zeros(
        n,
        dtype=[
            ("id", "<i8"),
            ("ra", "<f8"),
            ("dec", "<f8"),
            ("mag", "<f4"),
            ("pm1", "<f4"),
            ("pm2", "<f4"),
        ],
    )
    records["id"] = np.arange(1, n + 1)
    records["ra"] = rng.uniform(0, 360, n)
    records["dec"] = rng.uniform(-80, 80, n)
    records["mag"] = rng.uniform(2, 8, n)
    records["pm1"] = rng.normal(0, 30, n)
    records["pm2"] = rng.normal(0, 30, n)
    path = tmp_path / "cat.bin"
    with open(path, "wb") as f:
        f.write(b"GDR3" + (1).to_bytes(4, "little") + n.to_bytes(8, "little"))
        f.write(records.tobytes())
    catalog = read_gaia_catalog(path)
    assert catalog.proper_motions and catalog.note == ""
    assert np.allclose(catalog.pmra_mas_per_yr, records["pm1"])
    path.write_bytes(b"GDR3" + (1).to_bytes(4, "little") + (n + 1).to_bytes(8, "little"))
    with pytest.raises(ConfigError, match="truncated"):
        read_gaia_catalog(path)


# ---------------------------------------------------------------- places


def _barnard_catalog(ra_deg: float = 269.44850252543, dec_deg: float = 4.73942005) -> StarCatalog:
    """One star with Barnard's star's proper motion (Gaia DR3, mas/yr) at J2016.0."""
    return StarCatalog(
        ids=np.array([1]),
        ra_deg=np.array([ra_deg]),
        dec_deg=np.array([dec_deg]),
        g_mag=np.array([5.0]),
        pmra_mas_per_yr=np.array([-801.551]),
        pmdec_mas_per_yr=np.array([10362.394]),
    )


def test_proper_motion_moves_a_star_by_the_expected_amount():
    catalog = _barnard_catalog()
    u16 = places_at_epoch(catalog, np.array([0]), 2016.0)[0]
    u26 = places_at_epoch(catalog, np.array([0]), 2026.0)[0]
    assert np.allclose(u16, unit_vectors(catalog.ra_deg, catalog.dec_deg)[0], atol=1e-15)
    moved_arcsec = math.acos(min(1.0, float(u16 @ u26))) / ARCSEC
    expected = 10.0 * math.hypot(-801.551, 10362.394) * 1e-3
    assert moved_arcsec == pytest.approx(expected, abs=1e-3)  # 103.93 arcsec
    # direction: north-east components in the tangent plane
    ra, dec = math.radians(catalog.ra_deg[0]), math.radians(catalog.dec_deg[0])
    east = np.array([-math.sin(ra), math.cos(ra), 0.0])
    north = np.array([-math.sin(dec) * math.cos(ra), -math.sin(dec) * math.sin(ra), math.cos(dec)])
    assert (u26 - u16) @ east / ARCSEC == pytest.approx(-8.01551, abs=1e-3)
    assert (u26 - u16) @ north / ARCSEC == pytest.approx(103.62394, abs=2e-3)


def test_proper_motion_through_the_frame(small_sim: SkySimulator):
    """A high-proper-motion star at the boresight: its true pixel moves between two epochs by
    its motion over the lens's local scale."""
    sim = SkySimulator(small_sim.world, small_sim.settings, _barnard_catalog())
    u = unit_vectors(np.array([269.44850252543]), np.array([4.73942005]))[0]
    # an attitude with the sensor's boresight on the star
    z = u
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    r_sensor = np.stack([x, np.cross(z, x), z])
    t1, t2 = datetime(2016, 1, 1, 12, tzinfo=UTC), datetime(2026, 1, 1, 12, tzinfo=UTC)
    a, b = sim.stars_in_view(r_sensor, t1), sim.stars_in_view(r_sensor, t2)
    assert len(a) == len(b) == 1
    moved_px = math.hypot(b.x_px[0] - a.x_px[0], b.y_px[0] - a.y_px[0])
    dt_yr = julian_year(t2) - julian_year(t1)
    expected_arcsec = dt_yr * math.hypot(-801.551, 10362.394) * 1e-3
    t = sim.truth
    scale_arcsec_per_px = t.pitch_mm / t.focal_mm / ARCSEC  # at the axis, distortion ~r^2
    assert moved_px == pytest.approx(expected_arcsec / scale_arcsec_per_px, rel=2e-3)
    # and the place recorded is the place at the epoch
    assert b.dec_deg[0] - a.dec_deg[0] == pytest.approx(dt_yr * 10.362394 / 3600, rel=1e-3)


def test_aberration_moves_stars_by_about_20_arcsec_varying_by_a_few_across_17_deg():
    from astropy.coordinates import get_body_barycentric_posvel
    from astropy.time import Time

    time_utc = datetime(2026, 3, 20, 12, tzinfo=UTC)
    _, velocity = get_body_barycentric_posvel("earth", Time(time_utc))
    v_earth = velocity.xyz.to_value("km/s")
    kappa_arcsec = np.linalg.norm(v_earth) / 299792.458 / ARCSEC  # v / c: about 20.5 arcsec
    assert 20.0 < kappa_arcsec < 21.0
    # a 17 x 17 deg field whose centre is 90 deg from the apex (the Earth's velocity)
    apex = v_earth / np.linalg.norm(v_earth)
    boresight = np.cross(apex, [0.0, 0.0, 1.0])
    boresight /= np.linalg.norm(boresight)
    x = np.cross([0.0, 0.0, 1.0], boresight)
    x /= np.linalg.norm(x)
    y = np.cross(boresight, x)
    g = np.tan(np.radians(np.linspace(-8.5, 8.5, 9)))
    gx, gy = np.meshgrid(g, g)
    v = boresight + gx.ravel()[:, None] * x + gy.ravel()[:, None] * y
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    shift = apparent_places(v, time_utc) - v
    size_arcsec = np.linalg.norm(shift, axis=-1) / ARCSEC
    # kappa sin(angle to the apex), the angle 90 deg +- at most 12 deg (the corners)
    expected = kappa_arcsec * np.sqrt(1.0 - (v @ apex) ** 2)
    assert np.allclose(size_arcsec, expected, atol=0.02)  # + the Sun's deflection (mas)
    assert np.all(size_arcsec > 0.97 * kappa_arcsec)
    centre = shift[len(v) // 2]
    spread_arcsec = np.linalg.norm(shift - centre, axis=-1).max() / ARCSEC
    assert 3.0 < spread_arcsec < 5.0  # kappa x 12 deg at the corners: about 4.2


def test_aberration_switch_moves_true_pixels(small_sim: SkySimulator):
    config = _config(HE)
    settings, _ = sky_settings(config)
    world = SimWorld(config)
    catalog = bundled_catalog(settings.render_mag)
    off = SkySimulator(world, settings, catalog)
    on = SkySimulator(world, SkySettings(**{**settings.__dict__, "aberration": True}), catalog)
    r_sensor = off.mount.T @ off.attitude(3)
    time_utc = off.frame_time(3, 10)
    a, b = off.stars_in_view(r_sensor, time_utc), on.stars_in_view(r_sensor, time_utc)
    common = np.intersect1d(a.ids[a.on_sensor], b.ids[b.on_sensor])
    assert common.size > 30
    ia = np.searchsorted(a.ids, common, sorter=np.argsort(a.ids))
    ib = np.searchsorted(b.ids, common, sorter=np.argsort(b.ids))
    ia, ib = np.argsort(a.ids)[ia], np.argsort(b.ids)[ib]
    moved = np.arccos(np.clip(np.sum(a.direction_sensor[ia] * b.direction_sensor[ib], -1), -1, 1))
    moved_arcsec = moved / ARCSEC
    assert moved_arcsec.max() < 20.8 and np.ptp(moved_arcsec) < 5.0
    assert np.all(np.hypot(b.x_px[ib] - a.x_px[ia], b.y_px[ib] - a.y_px[ia]) < 1.0)  # 26"/px
    assert np.array_equal(a.ra_deg[ia], b.ra_deg[ib])  # the catalog place is recorded as it is
    assert np.array_equal(a.apparent_ra_deg, a.ra_deg)  # and beside it the place rendered
    apparent = unit_vectors(b.apparent_ra_deg[ib], b.apparent_dec_deg[ib]) @ r_sensor.T
    assert np.allclose(apparent, b.direction_sensor[ib], atol=1e-12)


# ---------------------------------------------------------------- attitude


def test_quaternions_and_uniform_attitudes():
    rng = np.random.default_rng(3)
    boresights = []
    for _ in range(2000):
        r = random_rotation(rng)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.linalg.det(r) > 0
        q = quaternion_from_matrix(r)
        assert q[0] >= 0 and np.allclose(matrix_from_quaternion(q), r, atol=1e-12)
        boresights.append(r[2])
    z = np.array(boresights)
    # uniform on the sphere: each coordinate uniform on [-1, 1] (mean 0, sd 1/sqrt(3))
    sigma = 1 / math.sqrt(3) / math.sqrt(len(z))
    assert np.all(np.abs(z.mean(axis=0)) < 4 * sigma)
    assert np.all(np.abs(z.std(axis=0) - 1 / math.sqrt(3)) < 0.03)


# ---------------------------------------------------------------- stars and pixels


def test_true_pixels_are_the_simulators_projection_and_counts_match_the_catalog(
    small_sim: SkySimulator,
):
    sim = small_sim
    r_sensor = sim.mount.T @ sim.attitude(0)
    time_utc = sim.frame_time(0, 5)
    stars = sim.stars_in_view(r_sensor, time_utc)
    assert stars.on_sensor.sum() >= 15
    # the simulator's own projection of the catalog place
    d = unit_vectors(stars.ra_deg, stars.dec_deg) @ r_sensor.T
    x, y = project(d, sim.truth)
    assert np.allclose(x, stars.x_px, atol=1e-9) and np.allclose(y, stars.y_px, atol=1e-9)
    # brute force over the whole catalog: the same stars land on the array
    catalog = bundled_catalog(sim.settings.render_mag)
    v = catalog.unit_vectors @ r_sensor.T
    front = v[:, 2] > 0
    xa, ya = project(v[front], sim.truth)
    t = sim.truth
    on = (xa >= -0.5) & (xa < t.width_px - 0.5) & (ya >= -0.5) & (ya < t.height_px - 0.5)
    assert set(catalog.ids[front][on]) == set(stars.ids[stars.on_sensor])
    # fluxes from magnitudes
    assert np.allclose(
        stars.flux_e,
        sim.settings.zero_point_e_per_s * 10 ** (-0.4 * stars.g_mag) * sim.settings.exposure_s,
    )
    assert stars.g_mag.max() <= sim.settings.mag_limit + sim.settings.faint_margin_mag


def test_batched_spots_equal_the_renderers_own(small_sim: SkySimulator):
    renderer = small_sim.world.renderer
    x = np.array([10.3, 200.77, 255.5, 400.01])
    y = np.array([20.6, 100.25, 255.5, 31.99])
    boxes, bx0, by0 = render_boxes(renderer, x, y, (0.0, 0.0))
    lp = renderer.period_px
    for k in range(x.size):
        own = renderer.render(x[k], y[k], (int(bx0[k]), int(by0[k]), lp, lp), 1.0)
        assert np.allclose(boxes[k], own, rtol=0, atol=1e-13)


def test_rendered_spots_centre_on_the_true_pixels(quiet_sim: SkySimulator):
    """Noise-free render (expected electrons): each isolated, unsaturated star's spot in the
    frame is the simulator's own spot at its true pixel (the centres of gravity over 13 x 13 px
    agree to 2e-3 px, the neighbours' far tails; 0.05 px off would show 25 times that), and that
    centre of gravity is within 0.03 px of the true pixel (the plain CoG's own S-curve on this
    3 x 3 px spot; measured up to 0.020 px)."""
    sim = quiet_sim
    renderer = sim.world.renderer
    t = sim.truth
    half = 6
    offset = renderer.spot_centroid_offset_px()

    def cog(image, c, r):
        rows, cols = np.mgrid[r - half : r + half + 1, c - half : c + half + 1]
        return (image * cols).sum() / image.sum(), (image * rows).sum() / image.sum()

    errors, against_own = [], []
    for frame in (1, 2, 3):
        r_sensor = sim.mount.T @ sim.attitude(frame)
        stars = sim.stars_in_view(r_sensor, sim.frame_time(frame, 5))
        signal = sim.render_signal(stars)
        use = _isolated(stars, 16.0) & ~stars.saturated & (stars.g_mag <= 6.5)
        use &= (stars.x_px > half + 1) & (stars.x_px < t.width_px - half - 2)
        use &= (stars.y_px > half + 1) & (stars.y_px < t.height_px - half - 2)
        for k in np.flatnonzero(use):
            x, y = float(stars.x_px[k]), float(stars.y_px[k])
            c, r = round(x), round(y)
            roi = (c - half, r - half, 2 * half + 1, 2 * half + 1)
            win = signal[r - half : r + half + 1, c - half : c + half + 1]
            cx, cy = cog(win, c, r)
            ox, oy = cog(renderer.render(x, y, roi, 1.0), c, r)
            sx, _ = cog(renderer.render(x + 0.05, y, roi, 1.0), c, r)
            assert abs(sx - ox) > 0.03
            against_own.append(math.hypot(cx - ox, cy - oy))
            errors.append(math.hypot(cx - x - offset[0], cy - y - offset[1]))
            assert win.sum() == pytest.approx(stars.flux_e[k], rel=0.01)  # the window holds it
    assert len(errors) >= 10
    assert max(against_own) < 2e-3  # neighbours' far tails; measured up to 1.0e-3
    assert max(errors) < 0.03


def test_flux_follows_magnitude_in_the_frame(quiet_sim: SkySimulator):
    """Noise-free ADU frame (expected values rounded to ADU): isolated unsaturated stars of
    G <= 6 give their G differences from -2.5 log10 of their summed electrons to 0.015 mag
    (rounding 225 pixels: 0.15 % rms at G 6; the 15 x 15 window's loss varies by 0.4 %), and
    saturated stars sit at the ADC's top."""
    sim = quiet_sim
    spec = sim.world.detector.spec
    floor_adu = spec.bias_adu + (
        (sim.settings.background_e_per_s_per_px + spec.dark_current_e_per_s)
        * sim.settings.exposure_s
        / spec.gain_e_per_adu
    )
    t = sim.truth
    half = 7
    measured, g, n_saturated = [], [], 0
    for number in (2, 3, 4):
        frame = sim.sky_frame(number, 5)
        stars = frame.stars
        use = _isolated(stars, 2 * half + 4) & ~stars.saturated & (stars.g_mag <= 6.0)
        use &= (stars.x_px > half + 1) & (stars.x_px < t.width_px - half - 2)
        use &= (stars.y_px > half + 1) & (stars.y_px < t.height_px - half - 2)
        for k in np.flatnonzero(use):
            c, r = round(float(stars.x_px[k])), round(float(stars.y_px[k]))
            win = frame.image[r - half : r + half + 1, c - half : c + half + 1].astype(float)
            measured.append((win - floor_adu).sum() * spec.gain_e_per_adu)
            g.append(stars.g_mag[k])
        for k in np.flatnonzero(stars.saturated & stars.on_sensor):
            c = int(np.clip(round(float(stars.x_px[k])), 0, t.width_px - 1))
            r = int(np.clip(round(float(stars.y_px[k])), 0, t.height_px - 1))
            peak = frame.image[max(0, r - 2) : r + 3, max(0, c - 2) : c + 3].max()
            assert peak >= min(spec.adc_max_adu, spec.full_well_e / spec.gain_e_per_adu) - 1
            n_saturated += 1
    assert len(g) >= 8 and n_saturated >= 1
    instrumental = -2.5 * np.log10(np.array(measured))
    g = np.array(g)
    # differences against the brightest used star
    k0 = int(np.argmin(g))
    assert np.ptp(g) > 1.0
    assert np.allclose(instrumental - instrumental[k0], g - g[k0], atol=0.015)
    # the zero point: 99.0-99.7 % of the flux in the window
    zp = -2.5 * np.log10(sim.settings.zero_point_e_per_s * sim.settings.exposure_s)
    assert np.all((instrumental - g - zp > 0.0) & (instrumental - g - zp < 0.015))


# ---------------------------------------------------------------- refusals


def test_detector_mount_and_bad_input_are_refused(tmp_path: Path):
    detector_bench = load_config(CONFIGS / "sim-cao2019.toml")
    with pytest.raises(ConfigError, match="sensor-mount"):
        write_sky_frames(detector_bench, 2, tmp_path / "a")
    assert not (tmp_path / "a").exists()
    small = load_config(SMALL)
    with pytest.raises(ConfigError, match="--images"):
        write_sky_frames(small, 0, tmp_path / "b")
    with pytest.raises(ConfigError, match="--mag"):
        write_sky_frames(small, 1, tmp_path / "b", mag=float("nan"))
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "keep.txt").write_text("x")
    with pytest.raises(ConfigError, match="not an empty folder"):
        write_sky_frames(small, 1, tmp_path / "c")
    assert (tmp_path / "c" / "keep.txt").read_text() == "x"
    runner = CliRunner()
    result = runner.invoke(
        main,
        [
            "sim",
            "sky",
            "--config",
            str(CONFIGS / "sim-cao2019.toml"),
            "--images",
            "1",
            "--out",
            str(tmp_path / "d"),
        ],
    )
    assert result.exit_code == 2 and "sensor-mount" in result.output
    assert "Traceback" not in result.output
    result = runner.invoke(
        main,
        [
            "sim",
            "sky",
            "--config",
            str(tmp_path / "nope.toml"),
            "--images",
            "1",
            "--out",
            str(tmp_path / "e"),
        ],
    )
    assert result.exit_code == 2 and "no such file" in result.output


def test_sky_config_keys_are_checked():
    base = SMALL.read_text()
    bad = base.replace(
        "dark_frames = 2",
        'dark_frames = 2\ntime_start_utc = "2026-05-01T00:00:00Z"\n'
        'time_end_utc = "2026-04-01T00:00:00Z"\nmag_limt = 6.0',
    )
    with pytest.raises(ConfigError) as caught:
        load_config_text(bad, str(SMALL), base_dir=SMALL.parent)
    text = str(caught.value)
    assert "sim.sky.mag_limt: unknown key" in text
    bad = base.replace("exposure_ms = 800.0", 'exposure_ms = -1\ntime_end_utc = "2027-01-01"')
    with pytest.raises(ConfigError) as caught:
        load_config_text(bad, str(SMALL), base_dir=SMALL.parent)
    text = str(caught.value)
    assert "sim.sky.exposure_ms: must be > 0" in text and "sim.sky.time_end_utc" in text
    ordered = base.replace(
        "dark_frames = 2",
        'dark_frames = 2\ntime_start_utc = "2026-05-01T00:00:00Z"\n'
        'time_end_utc = "2026-04-01T00:00:00Z"',
    )
    with pytest.raises(ConfigError, match="is before time_start_utc"):
        load_config_text(ordered, str(SMALL), base_dir=SMALL.parent)
    # absent, the section takes its defaults (and a config without it hashes as before it)
    he = load_config(HE)
    assert he.sim.sky is None and "[sim.sky]" not in he.to_toml()
    settings, sky = sky_settings(he)
    assert (settings.mag_limit, settings.exposure_ms, sky.format) == (6.5, 100.0, "fits")


# ---------------------------------------------------------------- files


def test_file_layout_lossless_fits_and_truth(tmp_path: Path):
    out = tmp_path / "sky-run"
    result = CliRunner().invoke(
        main,
        [
            "sim",
            "sky",
            "--config",
            str(SMALL),
            "--images",
            "2",
            "--out",
            str(out),
            "--seed",
            "7",
            "--mag",
            "6.0",
            "--exposure-ms",
            "500",
        ],
    )
    assert result.exit_code == 0, result.output
    with open(out / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["file", "role", "time_utc", "exposure_ms", "aberration"]
    assert [r["role"] for r in rows] == ["sky", "sky", "dark", "dark"]
    assert [r["aberration"] for r in rows] == ["false", "false", "", ""]
    assert [r["file"] for r in rows] == [
        "sky/000000.fits",
        "sky/000001.fits",
        "dark/000000.fits",
        "dark/000001.fits",
    ]
    assert all(r["time_utc"].endswith("Z") and r["exposure_ms"] == "500" for r in rows)
    truth = json.loads((out / "truth.json").read_text())
    assert truth["complete"] and truth["seed"] == 7
    assert truth["config_hash"] == load_bench_config(SMALL).hash()
    assert truth["settings"]["mag_limit"] == 6.0 and truth["settings"]["exposure_ms"] == 500.0
    # the frames read back equal the simulator's integer frames (lossless compression)
    config = load_config(SMALL)
    settings, _ = sky_settings(config, seed=7, mag=6.0, exposure_ms=500.0)
    sim = SkySimulator(SimWorld(config), settings, bundled_catalog(settings.render_mag))
    for k, row in enumerate(rows[:2]):
        with fits.open(out / row["file"]) as hdus:
            hdu = hdus[1]
            assert isinstance(hdu, fits.CompImageHDU)
            assert hdu.compression_type == "RICE_1"
            assert hdu.header["EXPTIME"] == pytest.approx(0.5)
            start = datetime.fromisoformat(hdu.header["DATE-OBS"] + "+00:00")
            mid = datetime.fromisoformat(row["time_utc"])
            assert (mid - start).total_seconds() == pytest.approx(0.25, abs=1e-3)
            data = hdu.data
        frame = sim.sky_frame(k, 2)
        assert data.dtype.kind in "ui" and np.array_equal(data, frame.image)
        record = truth["frames"][k]
        assert record["file"] == row["file"] and record["time_utc"] == row["time_utc"]
        r_camera = np.array(record["rotation_matrix"])
        assert np.allclose(r_camera, SENSOR_TO_CAMERA @ frame.rotation_icrs_to_sensor)
        assert np.allclose(matrix_from_quaternion(record["quaternion_wxyz"]), r_camera)
        xs = [s["x_px"] for s in record["stars"]]
        assert np.allclose(xs, frame.stars.x_px)
        assert record["stars_within_limit"] == int(
            (frame.stars.on_sensor & (frame.stars.g_mag <= 6.0)).sum()
        )
    with fits.open(out / "dark" / "000000.fits") as hdus:
        dark = hdus[1].data
        assert hdus[1].header["IMAGETYP"] == "DARK"
    assert np.array_equal(dark, sim.dark_frame(0).image)
    assert dark.max() < 200  # bias 100 + dark and read noise, no star


def test_a_stopped_run_keeps_its_frames_and_their_truth(tmp_path: Path):
    class Stop(Exception):
        pass

    def _stop_after_two(frame, name):
        if frame.role == "sky" and frame.number == 1:
            raise Stop

    with pytest.raises(Stop):
        write_sky_frames(load_config(SMALL), 4, tmp_path / "stopped", on_frame=_stop_after_two)
    truth = json.loads((tmp_path / "stopped" / "truth.json").read_text())
    assert truth["complete"] is False and len(truth["frames"]) == 2
    with open(tmp_path / "stopped" / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["file"] for r in rows] == ["sky/000000.fits", "sky/000001.fits"]
    assert all((tmp_path / "stopped" / r["file"]).is_file() for r in rows)


def test_npy_format(tmp_path: Path):
    text = SMALL.read_text().replace("dark_frames = 2", 'dark_frames = 1\nformat = "npy"')
    config = load_config_text(text, str(SMALL), base_dir=SMALL.parent)
    outcome = write_sky_frames(config, 1, tmp_path / "npy")
    image = np.load(tmp_path / "npy" / "sky" / "000000.npy")
    assert image.dtype == np.uint16 and image.shape == (512, 512)
    assert (tmp_path / "npy" / "dark" / "000000.npy").is_file()
    assert outcome.n_sky == 1 and outcome.n_dark == 1


def test_frames_are_made_and_written_one_at_a_time(tmp_path: Path, small_sim: SkySimulator):
    assert inspect.isgeneratorfunction(SkySimulator.sky_frames)
    assert inspect.isgeneratorfunction(SkySimulator.dark_frames)
    config = load_config(SMALL)
    alive: list[weakref.ref] = []
    held: list[int] = []

    def _check(frame, name):
        gc.collect()
        held.append(sum(ref() is not None for ref in alive))
        alive.append(weakref.ref(frame.image))

    write_sky_frames(config, 2, tmp_path / "mem", on_frame=_check)
    # when each frame is on disk, no earlier frame's image is still referenced anywhere
    assert held == [0, 0, 0, 0]  # 2 sky, 2 dark frames


@pytest.fixture(scope="module")
def solver_db():
    """A tetra3rs database of the bundled catalog at its own epoch (J2016.0: the places the
    frames are rendered at), for 14-24 deg fields."""
    tetra3rs = pytest.importorskip("tetra3rs")
    return tetra3rs.SolverDatabase.generate_from_gaia(
        max_fov_deg=24, min_fov_deg=14, star_max_magnitude=6.5, epoch_proper_motion_year=2016.0
    )


def _attitude_error_arcsec(r_solved, r_truth) -> float:
    """Angle between two attitudes from the antisymmetric part (tetra3rs's matrices are single
    precision: the trace loses small angles)."""
    diff = np.asarray(r_solved) @ np.asarray(r_truth).T
    assert np.allclose(diff, np.eye(3), atol=1e-2)
    axis = np.array([diff[2, 1] - diff[1, 2], diff[0, 2] - diff[2, 0], diff[1, 0] - diff[0, 1]])
    return float(np.linalg.norm(axis) / 2 / ARCSEC)


def test_tetra3rs_identifies_the_rendered_frames(small_sim: SkySimulator, solver_db):
    """The small bench's noisy frames, through tetra3rs's own star extraction and lost-in-space
    solve (pinhole at the nominal focal length, the true principal point): every frame is
    identified, its stars among the rendered ones, at the recorded attitude to within what the
    lens's distortion, unmodelled here (-4 px at the corners, 141 arcsec/px), leaves."""
    tetra3rs = pytest.importorskip("tetra3rs")
    sim = small_sim
    t = sim.truth
    focal_px = t.focal_mm / t.pitch_mm
    model = tetra3rs.CameraModel(
        focal_length_px=focal_px,
        image_width=t.width_px,
        image_height=t.height_px,
        crpix=list(t.principal_offset_px),
    )
    errors = []
    for k in (0, 1, 2):
        frame = sim.sky_frame(k, 3)
        found = tetra3rs.extract_centroids(frame.image.astype(np.float64), max_centroids=60)
        solved = solver_db.solve_from_centroids(
            found.centroids,
            camera_model=model,
            image_width=t.width_px,
            image_height=t.height_px,
            fov_max_error_deg=1.0,
        )
        assert solved, f"frame {k}: not identified"
        assert set(int(i) for i in solved.matched_catalog_ids) <= set(
            int(i) for i in frame.stars.ids
        )
        error = _attitude_error_arcsec(
            solved.rotation_matrix_icrs_to_camera, frame.rotation_icrs_to_camera
        )
        errors.append(error)
    assert max(errors) < 200.0  # measured 30-97 arcsec (0.2-0.7 px); the principal point
    # left out would add 412 arcsec, a wrong axis or sign degrees


def test_tetra3rs_solves_the_truth_to_the_recorded_attitude(solver_db):
    """The recorded attitude is the one tetra3rs gives: identify the true stars of a He frame
    (pixels through an ideal pinhole with the true principal point, so the lens's distortion
    does not enter) and compare its rotation and quaternion with truth's."""
    tetra3rs = pytest.importorskip("tetra3rs")
    config = _config(HE)
    settings, _ = sky_settings(config)
    sim = SkySimulator(SimWorld(config), settings, bundled_catalog(settings.render_mag))
    t = sim.truth
    focal_px = t.focal_mm / t.pitch_mm
    cx, cy = t.principal_point_px
    centre = ((t.width_px - 1) / 2, (t.height_px - 1) / 2)
    for k in (0, 1):
        r_sensor = sim.mount.T @ sim.attitude(k)
        stars = sim.stars_in_view(r_sensor, sim.frame_time(k, 2))
        use = stars.on_sensor & (stars.g_mag <= 6.5)
        d = stars.direction_sensor[use]
        x = cx - focal_px * d[:, 0] / d[:, 2]  # He eq. 1, no distortion
        y = cy - focal_px * d[:, 1] / d[:, 2]
        order = np.argsort(stars.g_mag[use])
        centroids = np.stack(
            [x - centre[0], y - centre[1], 10 ** (-0.4 * stars.g_mag[use])], axis=-1
        )[order]
        model = tetra3rs.CameraModel(
            focal_length_px=focal_px,
            image_width=t.width_px,
            image_height=t.height_px,
            crpix=[cx - centre[0], cy - centre[1]],
        )
        solved = solver_db.solve_from_centroids(
            centroids,
            camera_model=model,
            fov_estimate_deg=17,
            image_width=t.width_px,
            image_height=t.height_px,
            fov_max_error_deg=1,
        )
        assert solved, f"frame {k}: tetra3rs did not solve"
        r_truth = SENSOR_TO_CAMERA @ r_sensor
        r_t3 = np.array(solved.rotation_matrix_icrs_to_camera)
        assert _attitude_error_arcsec(r_t3, r_truth) < 0.5  # measured: 0.03 arcsec
        q_t3 = np.array(solved.quaternion)
        q_truth = quaternion_from_matrix(r_truth)
        assert min(np.abs(q_t3 - q_truth).max(), np.abs(q_t3 + q_truth).max()) < 1e-5
        matched = set(int(i) for i in solved.matched_catalog_ids)
        assert matched <= set(int(i) for i in stars.ids[use]) and len(matched) >= 20
