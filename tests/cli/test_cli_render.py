"""`station sim render` is a frame of the simulated camera: field aberrations and defocus apply.

The reference frame comes from `SimCamera.grab` on a world whose stage emulator is held at a pose
(its actual pose patched, so no positioning error) with the shutter open at the config's
intensity: the render with the star at that frame's true position must equal it bit for bit.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from sim_backend.camera import SimCamera
from sim_backend.world import SimWorld
from station.config import load_config
from station.devices import Roi

from .conftest import CAO, CONFIGS, station

FIELDPSF = CONFIGS / "sim-fieldpsf.toml"


def _defocusing_cao(tmp_path):
    """cao2019 (detector mount) with 20 waves RMS of defocus per mm of stage Z."""
    text = CAO.read_text()
    assert "defocus_waves_per_mm = 0.0" in text
    path = tmp_path / "cao-defocus.toml"
    path.write_text(text.replace("defocus_waves_per_mm = 0.0", "defocus_waves_per_mm = 20.0"))
    return path


CASES = {
    # sensor mount, star near the field corner, where coma and astigmatism are largest
    "field": (lambda tmp_path: FIELDPSF, {"U": 4.5, "V": -6.0, "W": 0.0}),
    # detector mount, stage Z = 0.03 mm: 0.6 waves RMS of defocus
    "defocus": (_defocusing_cao, {"X": 0.0123, "Y": -0.0071, "Z": 0.03}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_render_equals_a_simulated_camera_frame_bit_for_bit(case, tmp_path, monkeypatch):
    config_for, pose = CASES[case]
    config_path = config_for(tmp_path)
    config = load_config(config_path)
    world = SimWorld(config)
    monkeypatch.setattr(world.stage, "actual_pose", lambda t_sim=None: dict(pose))
    light = config.collimator.intensity
    monkeypatch.setattr(world.collimator, "optical_state", lambda t_sim=None: (True, light))
    spot = world.spot_state()
    if case == "field":
        assert np.hypot(*spot.field) > 0.6 and spot.defocus_mm == 0.0
    else:
        assert spot.field == (0.0, 0.0) and spot.defocus_mm == 0.03

    out = tmp_path / "render.png"
    args = ["--x", repr(spot.x_px), "--y", repr(spot.y_px), "--out", out]
    if case == "defocus":
        args += ["--defocus-mm", "0.03"]
    result = station("sim", "render", "--config", config_path, *args)
    assert result.exit_code == 0, result.output
    width, height, col0, row0 = map(
        int, re.search(r"(\d+)x(\d+) px at \((\d+), (\d+)\)", result.output).groups()
    )
    rendered = np.load(out.with_suffix(".npy"))

    camera = SimCamera(world, config.camera.exposure_ms, config.camera.gain)
    camera.connect()
    camera.set_roi(Roi(col0, row0, width, height))
    stack = camera.grab(1)  # step 0, frame 0: the render's default noise key
    assert stack.metadata["truth_x_px"] == [spot.x_px]
    assert rendered.dtype == np.uint16 and rendered.shape == (height, width)
    # bit-exact: the same render and keyed noise (step 0, frame 0) on one machine: exact
    np.testing.assert_array_equal(rendered, stack.frames[0])
    # the aberration or defocus is visible: the same star without it is another frame
    plain = dataclasses.replace(spot, field=(0.0, 0.0), defocus_mm=0.0)
    assert not np.array_equal(camera.expose(plain, light, step=0, frame=0), rendered)


def test_defocus_on_a_sensor_mount_is_refused(tmp_path):
    result = station(
        "sim", "render", "--config", FIELDPSF, "--x", "100", "--y", "100",
        "--defocus-mm", "0.1", "--out", tmp_path / "r.png",
    )  # fmt: skip
    assert result.exit_code == 2
    assert "translations do not defocus a sensor-mount bench" in result.output
