"""Real-optics effects of the simulator (issue 10 part A) against analytic truth, and the
promise that a config without the new keys renders what the renderer rendered before (the stored
references of tests/data/, to rounding).

Moments are taken over the renderer's period box (32 x 32 px about the star) of an F/20 spot
with a strong Gaussian pupil taper (rim amplitude 0.02): its OTF cut-off (0.83 cycles/px) is below
1 cycle/px, so the pixel sums of the image and of its first and second moments equal the
continuous integrals at any sub-pixel position, and the near-Gaussian PSF has no 1/r^3 tail (an
Airy pattern's second moment diverges), so what wraps around the box is negligible.
"""

from __future__ import annotations

import importlib.util
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from sim_backend.detector import Detector, DetectorSpec
from sim_backend.optics import (
    OpticsSpec,
    PupilMask,
    _pupil,
    blackbody_photons_per_nm,
    sampled_band,
)
from sim_backend.spot import PixelSpec, SpotRenderer, pixel_transfer
from sim_backend.world import SimWorld
from station.config import load_config, load_config_dict
from station.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
REFERENCE_SCRIPT = ROOT / "tests" / "data" / "make_reference_renders.py"
PITCH_UM = 10.0
F_NUMBER = 20.0  # well sampled: cut-off 10 um / (600 nm x 20) = 0.83 cycles/px
DEFOCUS = {4: 0.1}
TAPER = 0.02  # rim amplitude of the test spot's Gaussian pupil
BOX = (101, 100, 32, 32)  # the period box of the star at STAR: -16 <= c - x < 16
STAR = (116.2, 115.7)


def _reference_recipe():
    """tests/data/make_reference_renders.py, the script that wrote the stored references."""
    spec = importlib.util.spec_from_file_location("make_reference_renders", REFERENCE_SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


RECIPE = _reference_recipe()


@pytest.mark.parametrize("name", RECIPE.CONFIGS)
def test_configs_render_their_stored_reference_frames(name):
    """The renders and frames of the shipped configs are the stored ones (the renderer before
    the optical effects for the configs without their keys; see the script's provenance):
    renders within 1e-9 of their peak and frames within 1 ADU, since numpy's SIMD kernels
    round differently per CPU (measured: 2e-16 of the peak and 0 ADU with dispatch off)."""
    world = RECIPE.world_of(name)
    got = RECIPE.render_case(world)
    with np.load(RECIPE.OUT) as stored:
        roi, signal, frame = (stored[f"{name}/{k}"] for k in ("roi", "signal_e", "frame_adu"))
    np.testing.assert_array_equal(got["roi"], roi)  # integer window
    peak_e = signal.max()
    assert peak_e > 0.0
    np.testing.assert_allclose(got["signal_e"], signal, rtol=0, atol=1e-9 * peak_e)
    assert got["frame_adu"].dtype == frame.dtype == np.uint16
    assert np.abs(got["frame_adu"].astype(np.int64) - frame).max() <= 1
    if name in RECIPE.PLAIN_CONFIGS:  # no background gradient: a scalar, as before
        assert world.background_e_per_s((0, 0, 4, 3)) == world.background_e_per_s_per_px


def _moments(img: np.ndarray) -> tuple[float, float, float, float, float]:
    """(sum, mean x, mean y, var x, var y) of a BOX image, px."""
    rows, cols = np.mgrid[BOX[1] : BOX[1] + BOX[3], BOX[0] : BOX[0] + BOX[2]]
    total = img.sum()
    mx, my = (img * cols).sum() / total, (img * rows).sum() / total
    vx = (img * (cols - mx) ** 2).sum() / total
    vy = (img * (rows - my) ** 2).sum() / total
    return total, mx, my, vx, vy


def _render(optics: OpticsSpec | None = None, pixel: PixelSpec | None = None) -> np.ndarray:
    optics = optics or OpticsSpec(
        F_NUMBER, (600.0,), (1.0,), DEFOCUS, apodisation_edge_amplitude=TAPER
    )
    pixel = pixel or PixelSpec(PITCH_UM, 0.81)
    return SpotRenderer(optics, pixel).render(*STAR, BOX, 1e4)


@pytest.fixture(scope="module")
def plain() -> tuple[float, float, float, float, float]:
    return _moments(_render())


def test_charge_diffusion_adds_sigma_squared_and_keeps_flux(plain):
    sigma = 0.5
    total, mx, my, vx, vy = _moments(
        _render(pixel=PixelSpec(PITCH_UM, 0.81, diffusion_sigma_px=sigma))
    )
    assert total == pytest.approx(plain[0], rel=1e-3)
    assert vx - plain[3] == pytest.approx(sigma**2, abs=3e-3)
    assert vy - plain[4] == pytest.approx(sigma**2, abs=3e-3)
    assert (mx, my) == pytest.approx(plain[1:3], abs=1e-4)


def test_jitter_blur_adds_its_variance_per_axis(plain):
    optics = OpticsSpec(
        F_NUMBER,
        (600.0,),
        (1.0,),
        DEFOCUS,
        apodisation_edge_amplitude=TAPER,
        jitter_rms_px=(0.4, 0.2),
    )
    total, mx, my, vx, vy = _moments(_render(optics=optics))
    assert total == pytest.approx(plain[0], rel=1e-3)
    assert vx - plain[3] == pytest.approx(0.16, abs=3e-3)
    assert vy - plain[4] == pytest.approx(0.04, abs=3e-3)


def test_intra_pixel_gradient_shifts_the_cog_by_g_s2_over_12(plain):
    gx, gy = 0.6, -0.3
    pixel = PixelSpec(PITCH_UM, 0.81, response_gradient_per_px=(gx, gy))
    total, mx, my, _, _ = _moments(_render(pixel=pixel))
    assert total == pytest.approx(plain[0], rel=1e-6)  # the gradient's mean over the area is 0
    expected = (-gx * 0.81 / 12, -gy * 0.81 / 12)  # -0.0405, +0.02025 px
    assert (mx - plain[1], my - plain[2]) == pytest.approx(expected, abs=2e-4)
    offset = SpotRenderer(
        OpticsSpec(F_NUMBER, (600.0,), (1.0,), DEFOCUS), pixel
    ).spot_centroid_offset_px()
    assert offset == pytest.approx(expected, abs=1e-6)


def test_gradient_transfer_equals_a_fine_response_map():
    """The analytic transform of ``1 + g u`` on the 0.9 px square against a 90-cell map of it."""
    g = 0.8
    n, side = 100, 0.9
    centres = -0.5 + (np.arange(n) + 0.5) / n
    inside = np.abs(centres) < side / 2
    rmap = np.outer(inside, inside * (1 + g * centres))
    f = np.linspace(-1.5, 1.5, 31)
    analytic = pixel_transfer(PixelSpec(PITCH_UM, side**2, response_gradient_per_px=(g, 0.0)), f, f)
    by_map = pixel_transfer(PixelSpec(PITCH_UM, response_map=rmap), f, f)
    assert np.abs(analytic - by_map).max() < 2e-4
    assert abs(analytic[15, 15] - side**2) < 1e-12


RADIUS_SAMPLES = 60.0


def _area(mask: PupilMask) -> float:
    """Transmitted amplitude summed over the pupil, in units of the clear disc's pi R^2."""
    return float(np.abs(_pupil(RADIUS_SAMPLES, mask, {})).sum()) / (np.pi * RADIUS_SAMPLES**2)


def test_spiders_block_their_area_fraction():
    """n vanes of width w D from the centre to the rim block ``2 n w / pi`` of the disc, less
    their overlap at the centre (at most n w^2 / 2)."""
    n, w = 4, 0.03
    blocked = _area(PupilMask()) - _area(PupilMask(spider_vanes=n, spider_width=w))
    assert blocked == pytest.approx(2 * n * w / np.pi - n * w**2 / 4, abs=n * w**2 / 4 + 1e-3)
    assert _area(PupilMask(spider_vanes=n, spider_width=w, spider_angle_deg=45)) == pytest.approx(
        1 - blocked, abs=2e-3
    )


def test_gaussian_apodisation_transmits_the_gaussian_integral():
    """Amplitude exp(-a rho^2) over the disc integrates to ``pi R^2 (1 - e^-a) / a``."""
    edge = 0.5
    a = -np.log(edge)
    ratio = _area(PupilMask(apodisation_edge_amplitude=edge)) / _area(PupilMask())
    assert ratio == pytest.approx((1 - np.exp(-a)) / a, rel=2e-3)


def test_spiders_and_taper_keep_the_spot_flux(plain):
    optics = OpticsSpec(
        F_NUMBER,
        (600.0,),
        (1.0,),
        DEFOCUS,
        spider_vanes=3,
        spider_width=0.05,
        apodisation_edge_amplitude=0.6,
    )
    img = _render(optics=optics)
    assert img.sum() == pytest.approx(plain[0], rel=1e-3)
    assert np.abs(img - _render()).max() > 1e-3 * img.max()  # and change the spot


def test_blackbody_band_and_qe_weights():
    lines, weights = sampled_band((450.0, 750.0), 10.0, np.ones_like)
    assert (
        len(lines) == 30 and lines[0] == pytest.approx(455.0) and lines[-1] == pytest.approx(745.0)
    )
    assert np.allclose(weights, 1 / 30)
    qe = ((400.0, 0.0), (800.0, 1.0))
    _, by_qe = sampled_band((450.0, 750.0), 10.0, np.ones_like, qe)
    assert np.allclose(np.asarray(by_qe) / np.asarray(by_qe)[0], (np.asarray(lines) - 400) / 55)
    # photon radiance peaks at Wien's photon constant 3670 um K / T
    nm = np.linspace(300.0, 1500.0, 12001)
    peak = nm[np.argmax(blackbody_photons_per_nm(nm, 5000.0))]
    assert peak == pytest.approx(3.670e6 / 5000.0, rel=1e-3)


def test_continuous_band_is_sampled_finely_enough():
    """450-750 nm flat at F/20 (the most chromatic case of the tests: the cut-off crosses 1
    cycle/px): midpoint sampling converges at second order, and 10 nm moves the 5 x 5 CoG by
    < 5e-5 px from 5 nm (measured 2.0e-5; the F/1.2 bench: 1.6e-6 px, docs/config.md)."""
    pixel = PixelSpec(PITCH_UM, 0.81)
    images, cogs = [], []
    y5, x5 = np.mgrid[114:119, 114:119]
    for step_nm in (10.0, 5.0, 2.5):
        lines, weights = sampled_band((450.0, 750.0), step_nm, np.ones_like)
        renderer = SpotRenderer(OpticsSpec(F_NUMBER, lines, weights, {4: 0.6}), pixel)
        images.append(renderer.render(*STAR, BOX, 1.0))
        window = renderer.render(*STAR, (114, 114, 5, 5), 1.0)
        cogs.append(((window * x5).sum() / window.sum(), (window * y5).sum() / window.sum()))
    coarse = np.abs(images[0] - images[1]).max()
    fine = np.abs(images[1] - images[2]).max()
    assert coarse < 1e-3 * images[2].max() and fine < coarse / 3
    assert np.abs(np.subtract(cogs[0], cogs[1])).max() < 5e-5


def test_nonlinearity_is_quadratic_in_the_collected_charge():
    spec = DetectorSpec(
        read_noise_e=0.0,
        dark_current_e_per_s=0.0,
        bias_adu=0.0,
        full_well_e=4e4,
        bit_depth=16,
        noise=False,
        nonlinearity_per_e=-5e-6,
    )
    signal = np.array([[0.0, 1e3, 1e4, 3e4]])
    adu = Detector(spec, 4, 1, 0).expose(signal, 0.0, (0, 0, 4, 1), np.random.default_rng(0))
    assert adu.tolist() == np.rint(signal - 5e-6 * signal**2).tolist()
    with pytest.raises(ConfigError, match="nonlinearity_per_e"):
        DetectorSpec(full_well_e=4e4, nonlinearity_per_e=-2e-5)


def _cao(**sim: dict) -> dict:
    data = tomllib.loads((ROOT / "station" / "configs" / "sim-cao2019.toml").read_text())
    for section, values in sim.items():
        data["sim"].setdefault(section, {}).update(values)
    return data


def test_sim_values_override_the_sensor_and_reach_the_truth():
    data = _cao(
        optics={"f_number": 2.0, "wavelength_nm": 650.0},
        detector={"pixel_pitch_um": 5.5, "fill_factor": 0.6, "diffusion_sigma_px": 0.3},
    )
    world = SimWorld(load_config_dict(data))
    assert (world.optics.f_number, world.optics.wavelengths_nm) == (2.0, (650.0,))
    assert (world.pixel.pitch_um, world.pixel.fill_factor) == (5.5, 0.6)
    truth = world.truth()
    assert truth["pitch_um"] == 5.5
    assert truth["optics"]["differs_from_sensor"] == [
        "f_number",
        "fill_factor",
        "light",
        "pixel_pitch_um",
    ]
    assert truth["optics"]["diffusion_sigma_px"] == 0.3
    # the detector moves 0.011 mm: 2 true pixels of 5.5 um, not 1.1 of the sensor's 10 um
    world.stage.set_step(1)
    assert world.camera_truth.pitch_um == 5.5


def test_blackbody_spectrum_with_qe_reaches_the_world():
    data = _cao(
        source={
            "spectrum": "blackbody",
            "temperature_k": 3200.0,
            "spectrum_range_nm": [450, 750],
            "spectrum_step_nm": 10.0,
        },
        detector={"qe_curve": [[400.0, 0.4], [600.0, 0.6], [800.0, 0.3]]},
    )
    world = SimWorld(load_config_dict(data))
    assert len(world.optics.wavelengths_nm) == 30
    assert world.truth()["optics"]["differs_from_sensor"] == ["light"]


def test_background_gradient_about_the_spot_home():
    world = SimWorld(
        load_config_dict(_cao(source={"background_gradient_e_per_s_per_px2": [20.0, -10.0]}))
    )
    level = world.background_e_per_s((126, 127, 5, 3))  # spot home (128, 128)
    assert level.shape == (3, 5)
    assert level[1, 2] == pytest.approx(500.0)
    assert level[1, 4] - level[1, 0] == pytest.approx(80.0)
    assert level[2, 0] - level[0, 0] == pytest.approx(-20.0)


@pytest.mark.parametrize(
    "sim, message",
    [
        (
            {"optics": {"wavelength_nm": 600.0, "band": [{"wavelength_nm": 500.0, "weight": 1.0}]}},
            "at most one",
        ),
        ({"source": {"spectrum": "flat"}}, "spectrum_range_nm"),
        ({"detector": {"qe_curve": [[500.0, 0.5]]}}, "qe_curve"),
        ({"detector": {"response_map_file": __file__, "fill_factor": 0.5}}, "replaces"),
        (
            {
                "optics": {"wavelength_nm": 650.0},
                "source": {"spectrum": "flat", "spectrum_range_nm": [500, 600]},
            },
            "not both",
        ),
    ],
)
def test_conflicting_light_is_a_config_error(sim, message):
    with pytest.raises(ConfigError, match=message):
        load_config_dict(_cao(**sim))


def test_stage_periodic_error_moves_the_true_spot():
    """Detector mount: the true spot moves by -(x + A sin(2 pi x / P)) / pitch."""
    amplitude_um, period_um = 0.05, 20.0
    stage = {"periodic_error_um": amplitude_um, "periodic_error_period_um": period_um}
    worlds = [SimWorld(load_config_dict(_cao(**extra))) for extra in ({}, {"stage": stage})]
    pose = {"X": 0.0123, "Y": -0.0031}  # mm
    for world in worlds:
        world.stage.actual_pose = lambda t_sim=None: pose
    plain, moved = (w.spot_state() for w in worlds)
    for axis, got, ref in (("X", moved.x_px, plain.x_px), ("Y", moved.y_px, plain.y_px)):
        error_um = amplitude_um * np.sin(2 * np.pi * pose[axis] * 1e3 / period_um)
        assert got - ref == pytest.approx(-error_um / PITCH_UM, abs=1e-12)
    assert worlds[1].truth()["stage_periodic_error_um"] == pytest.approx(amplitude_um)


def test_response_map_file_reaches_the_pixel(tmp_path):
    rmap = np.ones((4, 4))
    rmap[:, 2:] = 3.0
    np.save(tmp_path / "map.npy", rmap)
    world = SimWorld(
        load_config_dict(_cao(detector={"response_map_file": str(tmp_path / "map.npy")}))
    )
    # bit-exact: the configured map is passed through, not computed: exact
    assert world.pixel.fill_factor == 1.0 and np.array_equal(world.pixel.response_map, rmap)
    assert world.truth()["optics"]["spot_centroid_offset_px"][0] == pytest.approx(-0.125, abs=1e-5)
    with pytest.raises(ConfigError, match="response_map_file.*no such file"):
        load_config_dict(_cao(detector={"response_map_file": str(tmp_path / "no.npy")}))
    # a relative path is taken from the config file's folder, whatever the working directory
    (tmp_path / "bench").mkdir()
    np.save(tmp_path / "bench" / "map.npy", rmap)
    data = _cao(detector={"response_map_file": "map.npy"})
    (tmp_path / "bench" / "bench.toml").write_text(tomli_w.dumps(data))
    config = load_config(tmp_path / "bench" / "bench.toml")
    assert config.sim.detector.response_map_file == str((tmp_path / "bench" / "map.npy").resolve())
    with pytest.raises(ConfigError, match="response_map_file"):
        SimWorld(load_config_dict(_cao(detector={"response_map_file": __file__})))  # not a .npy
