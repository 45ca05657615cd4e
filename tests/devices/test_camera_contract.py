"""One contract for every camera: a window outside the sensor is `WindowOutsideSensor`.

Each camera is built connected with a known sensor size: the simulated camera (cao2019 bench,
256 x 256 px), the OpenCV camera behind a fake capture, the frame-file replay and the Basler
camera on pylon's own emulator (4096 x 4096 px).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

from drivers.camera_files import FrameFileCamera
from drivers.camera_opencv import OpenCvCamera
from sim_backend.camera import SimCamera
from sim_backend.world import SimWorld
from station.config import load_config
from station.devices import Camera, Roi
from station.errors import WindowOutsideSensor

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
SHAPE = (48, 64)  # rows, cols of the OpenCV and frame-file sensors


class StillCapture:
    """Stands in for `cv2.VideoCapture`: one 16-bit mono frame, forever."""

    def __init__(self, frame: np.ndarray) -> None:
        self.frame = frame

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return True

    def release(self):
        pass

    def set(self, prop, value):
        return True

    def get(self, prop):
        return 0.0

    def read(self):
        return True, self.frame


def _frame() -> np.ndarray:
    return np.random.default_rng(5).integers(0, 4096, size=SHAPE, dtype=np.uint16)


def sim_camera(tmp_path: Path) -> Camera:
    return SimCamera(SimWorld(load_config(CONFIGS / "sim-cao2019.toml")))


def opencv_camera(tmp_path: Path) -> Camera:
    frame = _frame()
    return OpenCvCamera(0, capture_factory=lambda index, api: StillCapture(frame))


def file_camera(tmp_path: Path) -> Camera:
    np.save(tmp_path / "f0.npy", _frame())
    (tmp_path / "manifest.csv").write_text("file,X,Y,Z,U,V,W\nf0.npy,0,0,0,0,0,0\n")
    return FrameFileCamera(tmp_path)


def pylon_camera(tmp_path: Path) -> Camera:
    os.environ.setdefault("PYLON_CAMEMU", "2")  # pylon's emulated cameras
    if importlib.util.find_spec("pypylon") is None and not os.environ.get("CI"):
        pytest.skip("pypylon is not installed: pip install -e '.[pylon]'")
    from drivers.camera_pylon import PylonCamera

    return PylonCamera(serial="0815-0000", bit_depth=12)


SENSOR_PX = {"sim": (256, 256), "opencv": SHAPE[::-1], "files": SHAPE[::-1], "pylon": (4096, 4096)}


@pytest.mark.parametrize(
    "kind, make",
    [
        ("sim", sim_camera),
        ("opencv", opencv_camera),
        ("files", file_camera),
        ("pylon", pylon_camera),
    ],
)
def test_a_window_outside_the_sensor_is_the_same_typed_error_in_every_camera(kind, make, tmp_path):
    camera = make(tmp_path)
    camera.connect()
    assert isinstance(camera, Camera)
    w, h = camera.width_px, camera.height_px
    assert (w, h) == SENSOR_PX[kind]
    inside = Roi(w - 5, h - 3, 5, 3)  # touches the bottom-right corner
    camera.set_roi(inside)
    assert camera.roi() == inside
    stack = camera.grab(1)
    assert stack.roi == inside and stack.frames.shape == (1, 3, 5)
    for outside in (
        Roi(-1, 0, 5, 3),
        Roi(0, -1, 5, 3),
        Roi(w - 4, 0, 5, 3),
        Roi(0, h - 2, 5, 3),
        Roi(0, 0, 0, 3),
        Roi(0, 0, 5, 0),
    ):
        with pytest.raises(WindowOutsideSensor, match=rf"camera: window .* {w}x{h} px sensor"):
            camera.set_roi(outside)
        assert camera.roi() == inside  # a refused window leaves the last one in place
    camera.set_roi(None)
    assert camera.roi() == Roi(0, 0, w, h)
    camera.close()
