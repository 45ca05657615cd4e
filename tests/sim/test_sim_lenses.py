"""Lenses outside the pinhole + Brown model, each against an independent analytic evaluation.

The projections against r(theta) at known angles, the tilted detector against an explicit
ray-plane intersection (and OpenCV's own tilted model), the map file at its nodes and on a bicubic
it must reproduce exactly, the decentred element against its first-order Brown equivalent; the
defaults against a copy of the pre-lens projection, bit for bit.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from sim_backend.geometry import (
    CameraTruth,
    DistortionSpec,
    LensSpec,
    lens_truth,
    load_distortion_map,
    project,
    rotation_matrix,
    star_direction_sensor,
)
from sim_backend.optics import OpticsSpec
from sim_backend.world import SimWorld
from station.config import load_config, load_config_text
from station.errors import ConfigError
from tests.shipped import HE_DISTORTION, HE_FOCAL_MM, HE_PITCH_UM, HE_WIDTH_PX

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "station" / "configs"
FOCAL_MM, PITCH_UM, SIZE_PX = HE_FOCAL_MM, HE_PITCH_UM, HE_WIDTH_PX  # the He sensor
BROWN = DistortionSpec(**HE_DISTORTION)
# the [sim.geometry] keys of a resolved config before the lens terms existed: absent lens keys
# must not appear in the resolved config
GEOMETRY_KEYS = {
    "focal_length_mm",
    "principal_offset_px",
    "distortion",
    "mounting_misalignment_deg",
    "spot_home_px",
    "stage_to_detector_rotation_deg",
    "stage_to_detector_scale",
}
OPTICS_KEYS = {
    "zernike_waves_rms",
    "field_zernike_waves_rms",
    "obscuration",
    "defocus_waves_per_mm",
}
BROWN_BENCHES = [
    "sim-cao2019-lab.toml",
    "sim-cao2019.toml",
    "sim-fieldpsf.toml",
    "sim-he2011.toml",
    "sim-wide25.toml",
]


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _truth(lens: LensSpec | None = None, distortion: DistortionSpec | None = None):
    """He et al.-sized camera with the axis point (-4.2, 3.1) px off the array centre."""
    return CameraTruth(
        FOCAL_MM,
        PITCH_UM,
        SIZE_PX,
        SIZE_PX,
        (-4.2, 3.1),
        distortion or DistortionSpec(),
        lens or LensSpec(),
    )


def _directions(n: int = 9, half_deg: float = 8.0) -> np.ndarray:
    """Sensor-frame unit vectors over the field, [n * n, 3]."""
    a = np.radians(np.linspace(-half_deg, half_deg, n))
    ax, ay = np.meshgrid(a, a)
    d = np.stack([np.tan(ax.ravel()), np.tan(ay.ravel()), np.ones(n * n)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _radius_mm(truth: CameraTruth, direction) -> float:
    x, y = project(direction, truth)
    cx, cy = truth.principal_point_px
    return float(np.hypot(x - cx, y - cy)) * PITCH_UM * 1e-3


# ---------------------------------------------------------------- defaults: bit for bit


def test_defaults_are_the_pinhole_and_eq8_bit_for_bit():
    """A copy of the projection as it was before the lens terms, operation for operation."""
    truth = _truth(distortion=BROWN)
    d = _directions(15, 9.0)
    x = -FOCAL_MM * d[:, 0] * (1.0 / d[:, 2])
    y = -FOCAL_MM * d[:, 1] * (1.0 / d[:, 2])
    r2 = x * x + y * y
    b = BROWN
    radial = b.k1 * r2 + b.k2 * r2**2 + b.k3 * r2**3
    decentre = 1.0 + b.p3 * r2
    dx = x * radial + (b.p1 * (r2 + 2.0 * x * x) + 2.0 * b.p2 * x * y) * decentre
    dy = y * radial + (2.0 * b.p1 * x * y + b.p2 * (r2 + 2.0 * y * y)) * decentre
    cx, cy = truth.principal_point_px
    pitch_mm = PITCH_UM * 1e-3
    got_x, got_y = project(d, truth)
    # bit-exact: one machine, the same elementwise IEEE operations in order: exact by design
    assert np.array_equal(got_x, cx + (x + dx) / pitch_mm)
    assert np.array_equal(got_y, cy + (y + dy) / pitch_mm)


@pytest.mark.parametrize("name", BROWN_BENCHES)
def test_shipped_brown_configs_resolve_without_lens_keys(name):
    resolved = tomllib.loads(load_config(CONFIGS / name).to_toml())["sim"]
    assert set(resolved["geometry"]) <= GEOMETRY_KEYS


@pytest.mark.parametrize("name", ["sim-he2011.toml", "sim-fieldpsf.toml", "sim-cao2019.toml"])
def test_shipped_benches_take_the_old_paths(name):
    world = SimWorld(load_config(CONFIGS / name))
    assert world.camera_truth.lens == LensSpec()
    assert dict(world.optics.field_zernike_power) == {}
    truth = world.truth()
    assert truth["axis_point_px"] == truth["principal_point_px"]
    assert truth["perpendicular_foot_px"] == truth["principal_point_px"]


def test_quadratic_field_terms_unchanged_and_higher_powers():
    common = dict(f_number=1.4, wavelengths_nm=(600.0,), weights=(1.0,))
    terms = {4: 0.8}
    quadratic = OpticsSpec(**common, zernike_waves_rms=terms, field_zernike_waves_rms={8: 0.15})
    h = (0.3, -0.7)
    h2 = h[0] ** 2 + h[1] ** 2
    assert quadratic.zernike_at(h) == {4: 0.8, 8: h2 * 0.15}
    quartic = OpticsSpec(
        **common,
        zernike_waves_rms=terms,
        field_zernike_waves_rms={7: 0.1, 8: 0.15},
        field_zernike_power={8: 4.0, 7: 3.0},
    )
    got = quartic.zernike_at(h)
    assert got[8] == pytest.approx(0.15 * np.hypot(*h) ** 4, rel=1e-14)
    assert got[7] == pytest.approx(0.1 * np.hypot(*h) ** 3, rel=1e-14)
    assert quartic.zernike_at((1.0, 0.0))[8] == pytest.approx(0.15)  # edge value as given


def test_field_power_must_name_a_field_term():
    text = (CONFIGS / "sim-fieldpsf.toml").read_text()
    good = text.replace("[sim.detector]", 'field_zernike_power = { "8" = 4 }\n\n[sim.detector]')
    assert load_config_text(good).sim.optics.noll_field_powers() == {8: 4.0}
    bad = text.replace("[sim.detector]", 'field_zernike_power = { "11" = 4 }\n\n[sim.detector]')
    with pytest.raises(ConfigError, match="field_zernike_power"):
        load_config_text(bad)


# ---------------------------------------------------------------- projections


@pytest.mark.parametrize("theta_deg", [0.5, 4.0, 8.5, 11.9])
def test_equidistant_gives_f_theta(theta_deg):
    theta = np.radians(theta_deg)
    d = np.array([np.sin(theta) * np.cos(0.7), np.sin(theta) * np.sin(0.7), np.cos(theta)])
    truth = _truth(LensSpec(projection="equidistant"))
    assert _radius_mm(truth, d) == pytest.approx(FOCAL_MM * theta, rel=1e-11)
    x, y = project(d, truth)  # the image is inverted: opposite azimuth
    cx, cy = truth.principal_point_px
    assert np.arctan2(y - cy, x - cx) == pytest.approx(0.7 - np.pi, abs=1e-9)


@pytest.mark.parametrize("theta_deg", [0.5, 8.5, 11.9])
def test_stereographic_and_the_blend(theta_deg):
    theta = np.radians(theta_deg)
    d = np.array([np.sin(theta), 0.0, np.cos(theta)])
    stereo = _truth(LensSpec(projection="stereographic"))
    assert _radius_mm(stereo, d) == pytest.approx(2 * FOCAL_MM * np.tan(theta / 2), rel=1e-11)
    blend = _truth(LensSpec(projection="equidistant", projection_blend=0.14))
    expected = 0.86 * FOCAL_MM * np.tan(theta) + 0.14 * FOCAL_MM * theta
    assert _radius_mm(blend, d) == pytest.approx(expected, rel=1e-11)


def test_on_axis_every_projection_images_the_axis_point():
    for lens in (LensSpec(projection="equidistant"), LensSpec(projection="stereographic")):
        truth = _truth(lens)
        x, y = project(np.array([0.0, 0.0, 1.0]), truth)
        assert (float(x), float(y)) == truth.principal_point_px


# ---------------------------------------------------------------- thin prism, decentred element


def test_thin_prism_is_the_opencv_formula():
    s = (2.0e-5, 3.0e-8, -1.5e-5, -2.0e-8)
    truth = _truth(LensSpec(thin_prism=s))
    d = _directions()
    x = -FOCAL_MM * d[:, 0] / d[:, 2]
    y = -FOCAL_MM * d[:, 1] / d[:, 2]
    r2 = x**2 + y**2
    cx, cy = truth.principal_point_px
    got_x, got_y = project(d, truth)
    pitch_mm = PITCH_UM * 1e-3
    np.testing.assert_allclose(got_x, cx + (x + s[0] * r2 + s[1] * r2**2) / pitch_mm, atol=1e-9)
    np.testing.assert_allclose(got_y, cy + (y + s[2] * r2 + s[3] * r2**2) / pitch_mm, atol=1e-9)


def test_decentred_element_is_radial_about_its_axis_and_brown_to_first_order():
    k = DistortionSpec(k1=2.0e-5, k2=2.9e-9)
    c_px = (0.6, -0.4)
    c_mm = np.array(c_px) * PITCH_UM * 1e-3
    truth = _truth(LensSpec(radial_centre_offset_px=c_px), distortion=k)
    d = _directions()
    x = -FOCAL_MM * d[:, 0] / d[:, 2]
    y = -FOCAL_MM * d[:, 1] / d[:, 2]
    rc2 = (x - c_mm[0]) ** 2 + (y - c_mm[1]) ** 2
    radial = k.k1 * rc2 + k.k2 * rc2**2
    cx, cy = truth.principal_point_px
    pitch_mm = PITCH_UM * 1e-3
    got_x, got_y = project(d, truth)
    np.testing.assert_allclose(got_x, cx + (x + (x - c_mm[0]) * radial) / pitch_mm, atol=1e-9)
    np.testing.assert_allclose(got_y, cy + (y + (y - c_mm[1]) * radial) / pitch_mm, atol=1e-9)
    # first order in the decentre: radial about c = eq. 8's p1 = -k1 c_x, p2 = -k1 c_y
    k1 = DistortionSpec(k1=2.0e-5)
    c_px = (20.0, -15.0)
    c_mm = np.array(c_px) * PITCH_UM * 1e-3
    decentred = project(d, _truth(LensSpec(radial_centre_offset_px=c_px), distortion=k1))
    brown = project(
        d, _truth(distortion=DistortionSpec(k1=k1.k1, p1=-k1.k1 * c_mm[0], p2=-k1.k1 * c_mm[1]))
    )
    plain = project(d, _truth(distortion=k1))
    effect = np.hypot(*(np.array(decentred) - np.array(plain)))
    mismatch = np.hypot(*(np.array(decentred) - np.array(brown)))
    assert np.max(effect) > 0.05  # px: the decentring is visible
    assert np.max(mismatch) < 0.03 * np.max(effect)  # second order in c / r


# ---------------------------------------------------------------- tilted detector


def _ray_plane_px(direction, tilt_deg, truth):
    """Explicit intersection, in OpenCV's camera frame (x_cv = -s_x, y_cv = -s_y): the ray from
    the projection centre meets the detector plane, which passes through the axis point (0, 0, f)
    and is turned by Rx(tau_x) @ Ry(tau_y); coordinates along the turned x and y axes."""
    turn = _rx(np.radians(tilt_deg[0])) @ _ry(np.radians(tilt_deg[1]))
    e1, e2, n = turn[:, 0], turn[:, 1], turn[:, 2]
    ray = np.array([-direction[0], -direction[1], direction[2]])
    axis_point = np.array([0.0, 0.0, FOCAL_MM])
    hit = ray * (n @ axis_point) / (n @ ray)
    cx, cy = truth.principal_point_px
    pitch_mm = PITCH_UM * 1e-3
    return cx + e1 @ (hit - axis_point) / pitch_mm, cy + e2 @ (hit - axis_point) / pitch_mm


@pytest.mark.parametrize("tilt_deg", [(0.03, 0.04), (-2.0, 0.5), (1.0, -3.0)])
def test_tilted_detector_is_a_ray_plane_intersection(tilt_deg):
    truth = _truth(LensSpec(detector_tilt_deg=tilt_deg))
    for direction in _directions(5):
        x, y = project(direction, truth)
        ex, ey = _ray_plane_px(direction, tilt_deg, truth)
        assert float(x) == pytest.approx(ex, abs=1e-8)
        assert float(y) == pytest.approx(ey, abs=1e-8)


def test_prism_and_tilt_agree_with_opencv():
    cv2 = pytest.importorskip("cv2")
    s_mm = (2.0e-5, 3.0e-8, -1.5e-5, -2.0e-8)
    tilt_deg = (1.5, -2.0)
    truth = _truth(LensSpec(thin_prism=s_mm, detector_tilt_deg=tilt_deg))
    f_px = FOCAL_MM / (PITCH_UM * 1e-3)
    cx, cy = truth.principal_point_px
    camera = np.array([[f_px, 0, cx], [0, f_px, cy], [0, 0, 1.0]])
    f = FOCAL_MM
    s_cv = (s_mm[0] * f, s_mm[1] * f**3, s_mm[2] * f, s_mm[3] * f**3)  # normalised units
    coeffs = np.array([0, 0, 0, 0, 0, 0, 0, 0, *s_cv, *np.radians(tilt_deg)], dtype=np.float64)
    d = _directions(5)
    points_cv = np.stack([-d[:, 0], -d[:, 1], d[:, 2]], axis=-1)
    image, _ = cv2.projectPoints(points_cv, np.zeros(3), np.zeros(3), camera, coeffs)
    x, y = project(d, truth)
    np.testing.assert_allclose(np.stack([x, y], axis=-1), image[:, 0, :], atol=1e-6)


def test_foot_of_the_perpendicular_and_the_pinhole_equivalent():
    """The truth's foot is the detector point nearest the projection centre; the equivalent
    untilted pinhole images every stage pose, roll circles included, onto the same pixel."""
    tilt_deg = (0.03, 0.04)
    mis = (0.03, -0.04, 0.1)
    truth = _truth(LensSpec(detector_tilt_deg=tilt_deg))
    record = lens_truth(truth, mis)
    turn = _rx(np.radians(tilt_deg[0])) @ _ry(np.radians(tilt_deg[1]))
    n = turn[:, 2]
    axis_point = np.array([0.0, 0.0, FOCAL_MM])
    foot = (n @ axis_point) * n
    cx, cy = truth.principal_point_px
    pitch_mm = PITCH_UM * 1e-3
    expected = (cx + turn[:, 0] @ (foot - axis_point) / pitch_mm,)
    expected += (cy + turn[:, 1] @ (foot - axis_point) / pitch_mm,)
    np.testing.assert_allclose(record["perpendicular_foot_px"], expected, atol=1e-9)
    assert record["perpendicular_distance_mm"] == pytest.approx(np.linalg.norm(foot), rel=1e-14)
    # 0.05 deg at 51.5 mm: 6.8 px between the axis point and the foot
    shift = np.hypot(expected[0] - cx, expected[1] - cy)
    assert shift == pytest.approx(FOCAL_MM * np.tan(np.radians(0.05)) / pitch_mm, rel=1e-6)

    eq = record["pinhole_equivalent"]
    offset = (
        eq["principal_point_px"][0] - (SIZE_PX - 1) / 2,
        eq["principal_point_px"][1] - (SIZE_PX - 1) / 2,
    )
    pinhole = CameraTruth(eq["focal_mm"], PITCH_UM, SIZE_PX, SIZE_PX, offset)
    eq_mis = tuple(eq["mounting_misalignment_deg"])
    for u, v, w in [(0, 0, 0), (5, -3, 0), (-7, 6, 20), (2, 2, -30)]:
        pose = {"U": u, "V": v, "W": w}
        a = project(star_direction_sensor(pose, mis), truth)
        b = project(star_direction_sensor(pose, eq_mis), pinhole)
        np.testing.assert_allclose(np.array(a, float), np.array(b, float), atol=1e-8)
    assert np.allclose(rotation_matrix(*eq_mis), rotation_matrix(*mis), atol=1e-3)
    axis_img = project(star_direction_sensor({}, mis), truth)
    np.testing.assert_allclose(record["platform_axis_image_px"], np.array(axis_img, float), atol=0)
    grid = record["platform_direction_grid"]
    for d_platform, pixel in zip(grid["directions"], grid["pixels_px"]):
        pose_free = rotation_matrix(*mis).T @ np.array(d_platform)  # sensor frame
        np.testing.assert_allclose(pixel, np.array(project(pose_free, truth), float), atol=1e-9)
        inside = 0 <= pixel[0] <= SIZE_PX - 1 and 0 <= pixel[1] <= SIZE_PX - 1
        assert inside


def test_no_stage_or_collimator_set_up_separates_axis_point_from_mounting():
    """docs/results.md, "Can the rotation method separate them?": two lenses whose axis points
    are 6.8 px apart (tilted detector; untilted pinhole at the foot, mount turned by the tilt)
    image every platform attitude and every collimated star direction, body rolls about the
    platform axis at 300..900 px included, onto the same pixel."""
    tilt_deg, mis = (0.03, 0.04), (0.03, -0.04, 0.1)
    tilted = _truth(LensSpec(detector_tilt_deg=tilt_deg))
    eq = lens_truth(tilted, mis)["pinhole_equivalent"]
    centre = (SIZE_PX - 1) / 2
    offset = (eq["principal_point_px"][0] - centre, eq["principal_point_px"][1] - centre)
    pinhole = CameraTruth(eq["focal_mm"], PITCH_UM, SIZE_PX, SIZE_PX, offset)
    assert np.hypot(*np.subtract(pinhole.principal_point_px, tilted.principal_point_px)) > 6.7
    mount_a, mount_b = rotation_matrix(*mis), rotation_matrix(*eq["mounting_misalignment_deg"])
    rng = np.random.default_rng(7)
    attitudes = []
    for radius_px in (300.0, 600.0, 900.0):  # roll circles: tilt off-axis, roll about platform Z
        tilt = np.degrees(np.arctan(radius_px * PITCH_UM * 1e-3 / FOCAL_MM))
        for roll in np.linspace(-180.0, 180.0, 13):
            attitudes.append(rotation_matrix(tilt, 0.0, 0.0) @ rotation_matrix(0.0, 0.0, roll))
    attitudes += [rotation_matrix(*rng.uniform(-8, 8, 3)) for _ in range(20)]
    stars = [np.array([0.0, 0.0, 1.0])] + [
        v / np.linalg.norm(v) for v in rng.normal([0, 0, 1], 0.05, (5, 3))
    ]
    for r_stage in attitudes:
        for star in stars:
            a = project((r_stage @ mount_a).T @ star, tilted)
            b = project((r_stage @ mount_b).T @ star, pinhole)
            np.testing.assert_allclose(np.array(a, float), np.array(b, float), atol=1e-8)


# ---------------------------------------------------------------- map file


def _write_map(path: Path, x, y, dx, dy) -> Path:
    np.savez(path, x_px=x, y_px=y, dx_px=dx, dy_px=dy)
    return path


def _small_truth(lens: LensSpec) -> CameraTruth:
    return CameraTruth(FOCAL_MM, PITCH_UM, 40, 30, (0.7, -0.4), DistortionSpec(), lens)


def _direction_to_px(truth: CameraTruth, x_px, y_px) -> np.ndarray:
    """Sensor direction whose pinhole image is (x_px, y_px)."""
    cx, cy = truth.principal_point_px
    pitch_mm = PITCH_UM * 1e-3
    d = np.stack(
        [-(np.asarray(x_px) - cx) * pitch_mm, -(np.asarray(y_px) - cy) * pitch_mm],
        axis=-1,
    )
    d = np.concatenate([d, np.full(d.shape[:-1] + (1,), FOCAL_MM)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def test_map_is_reproduced_at_its_nodes_and_is_bicubic(tmp_path):
    x = np.array([-0.5, 8.0, 17.0, 30.0, 39.5])
    y = np.array([-0.5, 9.0, 20.0, 29.5])
    rng = np.random.default_rng(11)
    dx, dy = rng.normal(0, 0.5, (2, y.size, x.size))
    m = load_distortion_map(_write_map(tmp_path / "m.npz", x, y, dx, dy), 40, 30)
    truth = _small_truth(LensSpec(distortion_map=m))
    gx, gy = np.meshgrid(x, y)
    px, py = project(_direction_to_px(truth, gx, gy), truth)
    np.testing.assert_allclose(px - gx, dx, atol=1e-9)
    np.testing.assert_allclose(py - gy, dy, atol=1e-9)

    def cubic(u, v):  # a bicubic is reproduced exactly between the nodes too
        return 0.3 + 1e-2 * u - 2e-3 * v + 1e-4 * u * v + 3e-6 * u**3 - 2e-6 * v**3 * u

    m3 = load_distortion_map(
        _write_map(tmp_path / "c.npz", x, y, cubic(gx, gy), -cubic(gy, gx)), 40, 30
    )
    truth3 = _small_truth(LensSpec(distortion_map=m3))
    qx, qy = np.meshgrid(np.linspace(0, 39, 7), np.linspace(0, 29, 5))
    px, py = project(_direction_to_px(truth3, qx, qy), truth3)
    np.testing.assert_allclose(px - qx, cubic(qx, qy), atol=1e-9)
    np.testing.assert_allclose(py - qy, -cubic(qy, qx), atol=1e-9)
    assert len(m3.sha256) == 64
    u, v, h = 12.3, 17.9, 1e-4  # the Jacobian the truth records, against central differences
    expected = [
        [
            (cubic(u + h, v) - cubic(u - h, v)) / (2 * h),
            (cubic(u, v + h) - cubic(u, v - h)) / (2 * h),
        ],
        [
            -(cubic(v, u + h) - cubic(v, u - h)) / (2 * h),
            -(cubic(v + h, u) - cubic(v - h, u)) / (2 * h),
        ],
    ]
    np.testing.assert_allclose(m3.jacobian(u, v), expected, atol=1e-8)


def test_map_must_cover_the_array(tmp_path):
    x = np.linspace(0.0, 30.0, 5)  # stops short of column 39
    y = np.linspace(-0.5, 29.5, 4)
    path = _write_map(tmp_path / "short.npz", x, y, np.zeros((4, 5)), np.zeros((4, 5)))
    with pytest.raises(ConfigError, match="must cover"):
        load_distortion_map(path, 40, 30)
    with pytest.raises(ConfigError, match="cannot read"):
        load_distortion_map(tmp_path / "absent.npz", 40, 30)


def test_map_path_resolves_against_the_config_folder(tmp_path, monkeypatch):
    folder = tmp_path / "bench"
    folder.mkdir()
    (folder / "sim-lens-map.npz").write_bytes((CONFIGS / "sim-lens-map.npz").read_bytes())
    text = (CONFIGS / "sim-lens-map.toml").read_text()
    (folder / "bench.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    config = load_config(folder / "bench.toml")
    assert config.sim.geometry.distortion_map == str(folder / "sim-lens-map.npz")
    with pytest.raises(ConfigError, match="distortion_map: no such file"):
        load_config_text(text)  # no file to take the folder from: the cwd, which lacks it
    monkeypatch.chdir(folder)
    assert load_config_text(text).sim.geometry.distortion_map == str(folder / "sim-lens-map.npz")
    (folder / "sim-lens-map.npz").unlink()
    with pytest.raises(ConfigError, match="sim.geometry.distortion_map: no such file"):
        load_config(folder / "bench.toml")


def test_config_refuses_a_blend_without_a_projection_and_a_wild_tilt():
    text = (CONFIGS / "sim-he2011.toml").read_text()
    blend = text.replace("[sim.geometry]\n", "[sim.geometry]\nprojection_blend = 0.3\n")
    with pytest.raises(ConfigError, match="projection_blend"):
        load_config_text(blend)
    tilt = text.replace("[sim.geometry]\n", "[sim.geometry]\ndetector_tilt_deg = [12.0, 0.0]\n")
    with pytest.raises(ConfigError, match="detector_tilt_deg"):
        load_config_text(tilt)


# ---------------------------------------------------------------- the benches


def _corner_displacement_px(world: SimWorld) -> float:
    """Largest displacement at the four corners against the paraxial pinhole, px."""
    truth = world.camera_truth
    pinhole = CameraTruth(
        truth.focal_mm, truth.pitch_um, truth.width_px, truth.height_px, truth.principal_offset_px
    )
    half_mm = truth.width_px / 2 * truth.pitch_mm
    corners = np.array(
        [[sx * half_mm, sy * half_mm, -FOCAL_MM] for sx in (-1, 1) for sy in (-1, 1)]
    )
    d = -corners / np.linalg.norm(corners, axis=-1, keepdims=True)
    a, b = np.array(project(d, truth)), np.array(project(d, pinhole))
    return float(np.max(np.hypot(*(a - b))))


def test_ftheta_bench_is_the_lens_of_the_issue():
    world = SimWorld(load_config(CONFIGS / "sim-lens-ftheta.toml"))
    lens = world.camera_truth.lens
    assert lens.projection == "equidistant" and any(lens.thin_prism)
    assert np.hypot(*lens.detector_tilt_deg) == pytest.approx(0.05)
    assert 3.0 < _corner_displacement_px(world) < 4.0
    truth = world.truth()
    assert 2.0 < np.hypot(*truth["principal_offset_px"]) < 8.0
    assert max(abs(m) for m in truth["mounting_misalignment_deg"][:2]) < 0.1
    foot_shift = np.subtract(truth["perpendicular_foot_px"], truth["axis_point_px"])
    assert np.hypot(*foot_shift) == pytest.approx(6.8, abs=0.1)


def test_radial_bench_has_no_decentring():
    world = SimWorld(load_config(CONFIGS / "sim-lens-radial.toml"))
    t = world.camera_truth
    assert (t.distortion.p1, t.distortion.p2, t.distortion.p3) == (0.0, 0.0, 0.0)
    assert t.lens.projection == "stereographic"
    assert not any(t.lens.thin_prism) and not any(t.lens.detector_tilt_deg)
    assert not any(t.lens.radial_centre_offset_px)
    assert 3.0 < _corner_displacement_px(world) < 4.5
    # radially symmetric about the axis point: a star at azimuth a lands at azimuth a + 180 deg
    cx, cy = t.principal_point_px
    for azimuth in np.radians([10.0, 100.0, 215.0]):
        theta = np.radians(7.0)
        d = np.array(
            [np.sin(theta) * np.cos(azimuth), np.sin(theta) * np.sin(azimuth), np.cos(theta)]
        )
        x, y = project(d, t)
        assert np.arctan2(cy - y, cx - x) == pytest.approx(
            np.angle(np.exp(1j * azimuth)), abs=1e-12
        )


def test_map_bench_ships_a_small_map():
    path = CONFIGS / "sim-lens-map.npz"
    assert path.stat().st_size < 200_000
    world = SimWorld(load_config(CONFIGS / "sim-lens-map.toml"))
    truth = world.truth()
    assert truth["distortion_map"]["path"] == str(path)
    assert 1.5 < _corner_displacement_px(world) < 2.5


def test_decentred_bench_is_outside_eq8():
    """Visible decentring (~0.9 px), which eq. 8's first-order p1, p2 match only to ~0.07 px."""
    world = SimWorld(load_config(CONFIGS / "sim-lens-decentred.toml"))
    t = world.camera_truth
    assert (t.distortion.p1, t.distortion.p2, t.distortion.p3) == (0.0, 0.0, 0.0)
    c_mm = np.array(t.lens.radial_centre_offset_px) * t.pitch_mm
    centred = CameraTruth(
        t.focal_mm, t.pitch_um, t.width_px, t.height_px, t.principal_offset_px, t.distortion
    )
    first_order = CameraTruth(
        t.focal_mm,
        t.pitch_um,
        t.width_px,
        t.height_px,
        t.principal_offset_px,
        DistortionSpec(
            t.distortion.k1,
            t.distortion.k2,
            t.distortion.k3,
            -t.distortion.k1 * c_mm[0],
            -t.distortion.k1 * c_mm[1],
        ),
    )
    d = _directions(15, 11.0)
    got = np.array(project(d, t))
    effect = np.max(np.hypot(*(got - np.array(project(d, centred)))))
    beyond = np.max(np.hypot(*(got - np.array(project(d, first_order)))))
    assert 0.5 < effect < 1.5
    assert 0.02 < beyond < 0.2
