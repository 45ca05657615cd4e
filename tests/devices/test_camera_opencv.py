"""OpenCvCamera with fake capture objects (no camera on the test machine)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from drivers.camera_opencv import OpenCvCamera
from station.devices import Camera, Roi
from station.errors import (
    DeviceError,
    DeviceNotConnected,
    DeviceTimeout,
    ProtocolError,
    WindowOutsideSensor,
)


class FakeCapture:
    """Stands in for `cv2.VideoCapture`: delivers `frames` in turn, records `set` calls."""

    def __init__(
        self, frames, opened=True, settable=(cv2.CAP_PROP_EXPOSURE, cv2.CAP_PROP_GAIN), size=None
    ):
        self.frames = list(frames)
        self.opened = opened
        self.settable = set(settable)
        self.props: dict[int, float] = {}
        self.size = size
        self.released = False
        self.n_read = 0

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return self.opened

    def release(self):
        self.released = True

    def set(self, prop, value):
        self.props[prop] = value
        return prop in self.settable or prop in (cv2.CAP_PROP_CONVERT_RGB, cv2.CAP_PROP_FORMAT)

    def get(self, prop):
        if self.size and prop == cv2.CAP_PROP_FRAME_WIDTH:
            return self.size[0]
        if self.size and prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return self.size[1]
        return self.props.get(prop, 0.0)

    def read(self):
        if not self.frames:
            return False, None
        frame = self.frames[self.n_read % len(self.frames)]
        self.n_read += 1
        return True, frame

    def getBackendName(self):  # noqa: N802 - OpenCV's name
        return "FAKE"


def mono16(seed: int, shape=(48, 64)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 65536, size=shape, dtype=np.uint16)


def camera_with(capture: FakeCapture) -> OpenCvCamera:
    return OpenCvCamera(3, capture_factory=lambda index, api: capture)


def test_16bit_mono_is_accepted_and_raw_frames_requested():
    frames = [mono16(i) for i in range(4)]
    capture = FakeCapture(frames)
    cam = camera_with(capture)
    assert isinstance(cam, Camera)
    cam.connect()
    assert capture.props[cv2.CAP_PROP_CONVERT_RGB] == 0
    assert capture.props[cv2.CAP_PROP_FORMAT] == -1
    assert (cam.width_px, cam.height_px) == (64, 48)
    assert "FAKE" in cam.identify()
    t0 = time.time()
    stack = cam.grab(3)
    assert stack.frames.dtype == np.uint16 and stack.frames.shape == (3, 48, 64)
    # bit-exact: integer frames passed through: exact
    np.testing.assert_array_equal(stack.frames[0], frames[1])  # frame 0 was the connect probe
    assert stack.roi == Roi(0, 0, 64, 48)
    assert np.all(stack.timestamps_s >= t0) and np.all(np.diff(stack.timestamps_s) >= 0)
    cam.close()
    assert capture.released


def test_software_roi():
    frames = [mono16(7)]
    cam = camera_with(FakeCapture(frames))
    cam.connect()
    roi = Roi(col0=10, row0=5, width=20, height=8)
    cam.set_roi(roi)
    stack = cam.grab(2)
    assert stack.roi == roi and stack.metadata["software_roi"]
    # bit-exact: a crop of integer frames: exact
    np.testing.assert_array_equal(stack.frames[1], frames[0][5:13, 10:30])
    with pytest.raises(WindowOutsideSensor, match="not inside the 64x48 px sensor"):
        cam.set_roi(Roi(60, 0, 10, 10))
    cam.set_roi(None)
    assert cam.roi() == Roi(0, 0, 64, 48)


def test_single_channel_3d_frames_are_accepted():
    cam = camera_with(FakeCapture([mono16(1)[:, :, None]]))
    cam.connect()
    assert cam.grab(1).frames.shape == (1, 48, 64)


def test_raw_y16_byte_buffer_is_decoded_little_endian():
    frame = mono16(2, (6, 8))
    raw = np.frombuffer(frame.astype("<u2").tobytes(), dtype=np.uint8).reshape(1, -1)
    cam = camera_with(FakeCapture([raw], size=(8, 6)))
    cam.connect()
    # bit-exact: integer frames decoded: exact
    np.testing.assert_array_equal(cam.grab(1).frames[0], frame)


@pytest.mark.parametrize(
    "frame",
    [
        np.zeros((48, 64, 3), np.uint8),  # silently converted BGR
        np.zeros((48, 64), np.uint8),  # 8-bit mono
        np.zeros((48, 64, 3), np.uint16),  # 16-bit colour
        np.zeros((48, 64), np.float32),
    ],
    ids=["bgr8", "mono8", "bgr16", "float"],
)
def test_converted_or_non_16bit_frames_are_refused(frame):
    capture = FakeCapture([frame])
    cam = camera_with(capture)
    with pytest.raises(ProtocolError, match="not raw 16-bit mono.*Y16.*FrameFileCamera") as info:
        cam.connect()
    assert info.value.device == "camera"
    assert capture.released
    with pytest.raises(DeviceNotConnected):
        cam.grab(1)


def test_no_device_is_a_clear_device_error():
    capture = FakeCapture([], opened=False)
    with pytest.raises(DeviceError, match="no camera at OpenCV index 3.*cable"):
        camera_with(capture).connect()
    assert capture.released


def test_real_opencv_with_no_camera_at_an_absurd_index():
    with pytest.raises(DeviceError, match="no camera at OpenCV index 97"):
        OpenCvCamera(97).connect()


def test_no_frame_is_a_timeout():
    cam = camera_with(FakeCapture([]))
    with pytest.raises(DeviceTimeout, match="delivered no frame"):
        cam.connect()


def test_exposure_and_gain():
    capture = FakeCapture([mono16(0)])
    cam = camera_with(capture)
    cam.connect()
    cam.set_exposure_ms(12.5)
    assert capture.props[cv2.CAP_PROP_EXPOSURE] == pytest.approx(125.0)  # V4L2 unit 0.1 ms
    assert cam.exposure_ms() == pytest.approx(12.5)
    cam.set_gain(2.0)
    assert cam.grab(1).metadata["gain"] == 2.0
    with pytest.raises(ValueError):
        cam.set_exposure_ms(0.0)
    capture.settable.clear()
    with pytest.raises(DeviceError, match="refused gain"):
        cam.set_gain(3.0)


def test_frame_size_change_is_a_protocol_error():
    cam = camera_with(FakeCapture([mono16(0), mono16(1, (24, 32))]))
    cam.connect()
    with pytest.raises(ProtocolError, match="frame size changed.*reconnect"):
        cam.grab(1)
