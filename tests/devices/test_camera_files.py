"""FrameFileCamera and its helpers on .npy, 16-bit TIFF and FITS frames in a tmp dir."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from astropy.io import fits

from drivers.camera_files import FrameFileCamera, load_frame, read_manifest
from station.devices import Camera, Roi
from station.errors import DeviceError, DeviceNotConnected, RunFileError, WindowOutsideSensor

HEADER = "file,X,Y,Z,U,V,W,exposure_ms,col0,row0\n"


def frame(seed: int, shape=(20, 30)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 65536, size=shape, dtype=np.uint16)


def write(path, data, fmt):
    if fmt == "npy":
        np.save(path, data)
    elif fmt == "tif":
        assert cv2.imwrite(str(path), data)
    else:
        fits.PrimaryHDU(data).writeto(path)


@pytest.fixture
def recording(tmp_path):
    """Six frames, two per pose, in the three formats; window at (100, 50)."""
    frames = {}
    lines = [HEADER]
    for i, fmt in enumerate(["npy", "tif", "fits", "npy", "tif", "fits"]):
        name = f"f{i}.{fmt}"
        frames[name] = frame(i)
        write(tmp_path / name, frames[name], fmt)
        pose = i // 2
        lines.append(f"{name},{pose * 0.5},0,0,0,{pose * 0.25},0,{10 + pose},100,50\n")
    (tmp_path / "manifest.csv").write_text("".join(lines))
    return tmp_path, frames


@pytest.mark.parametrize("fmt", ["npy", "tif", "fits"])
def test_load_frame_round_trip(tmp_path, fmt):
    data = frame(3)
    path = tmp_path / f"a.{fmt}"
    write(path, data, fmt)
    out = load_frame(path)
    assert out.dtype == np.uint16
    # bit-exact: integer frame file round trip: exact
    np.testing.assert_array_equal(out, data)


@pytest.mark.parametrize(
    ("fmt", "data"),
    [
        ("npy", np.zeros((4, 4), np.uint8)),
        ("npy", np.zeros((2, 4, 4), np.uint16)),
        ("tif", np.zeros((4, 4), np.uint8)),
        ("tif", np.zeros((4, 4, 3), np.uint16)),
        ("fits", np.zeros((4, 4), np.float32)),
    ],
    ids=["npy8", "npy-cube", "tif8", "tif-rgb16", "fits-float"],
)
def test_non_16bit_images_are_refused_naming_the_file(tmp_path, fmt, data):
    path = tmp_path / f"bad.{fmt}"
    write(path, data, fmt)
    with pytest.raises(RunFileError, match=rf"bad\.{fmt} holds .*not one 16-bit mono frame"):
        load_frame(path)


def test_missing_or_unreadable_frame_file(tmp_path):
    with pytest.raises(RunFileError, match="nope.npy not found"):
        load_frame(tmp_path / "nope.npy")
    (tmp_path / "junk.tif").write_bytes(b"not a tiff")
    with pytest.raises(RunFileError, match="junk.tif"):
        load_frame(tmp_path / "junk.tif")


def test_read_manifest(recording):
    directory, _ = recording
    rows = read_manifest(directory / "manifest.csv")
    assert len(rows) == 6
    assert rows[2]["pose"] == {"X": 0.5, "Y": 0.0, "Z": 0.0, "U": 0.0, "V": 0.25, "W": 0.0}
    assert rows[2]["exposure_ms"] == 11.0 and (rows[2]["col0"], rows[2]["row0"]) == (100, 50)
    assert rows[2]["line"] == 4 and rows[2]["path"] == (directory / "f2.fits").resolve()


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("file,X,Y,Z,U,V\n", r"line 1: header.*missing \['W'\]"),
        ("file,X,Y,Z,U,V,W,expo\n", r"line 1: .*unknown \['expo'\]"),
        ("file,X,Y,Z,U,V,W\na.npy,0,0,0,0,zero,0\n", r"line 2, column V: 'zero' is not a number"),
        (
            "file,X,Y,Z,U,V,W\na.npy,0,0,0,0,0,0\ngone.npy,0,0,0,0,0,0\n",
            r"line 3, column file: frame file .*gone.npy not found",
        ),
        ("file,X,Y,Z,U,V,W,col0\na.npy,0,0,0,0,0,0,-3\n", r"line 2, column col0: '-3'"),
        ("file,X,Y,Z,U,V,W,exposure_ms\na.npy,0,0,0,0,0,0,0\n", r"line 2, column exposure_ms"),
        ("file,X,Y,Z,U,V,W\na.npy,0,0,0,0,0,0,7\n", r"line 2: more cells"),
        ("file,X,Y,Z,U,V,W\n", "lists no frames"),
    ],
)
def test_bad_manifests_name_file_and_line(tmp_path, text, match):
    np.save(tmp_path / "a.npy", frame(0))
    (tmp_path / "manifest.csv").write_text(text)
    with pytest.raises(RunFileError, match=match) as info:
        read_manifest(tmp_path / "manifest.csv")
    assert "manifest.csv" in str(info.value)


def test_missing_manifest_is_an_error_of_the_camera(tmp_path):
    with pytest.raises(DeviceError, match="camera: manifest .* not found"):
        FrameFileCamera(tmp_path).connect()


def test_grab_replays_in_manifest_order(recording):
    directory, frames = recording
    cam = FrameFileCamera(directory)
    assert isinstance(cam, Camera)
    with pytest.raises(DeviceNotConnected):
        cam.grab(1)
    cam.connect()
    assert (cam.width_px, cam.height_px) == (130, 70)
    assert "6 frames" in cam.identify()
    assert cam.exposure_ms() == 10.0
    stack = cam.grab(4)
    assert stack.frames.shape == (4, 20, 30) and stack.frames.dtype == np.uint16
    for k in range(4):
        # bit-exact: integer frame files: exact
        np.testing.assert_array_equal(
            stack.frames[k], frames[f"f{k}." + "npy tif fits npy".split()[k]]
        )
    assert stack.roi == Roi(100, 50, 30, 20)
    assert stack.metadata["exposure_ms"] == [10.0, 10.0, 11.0, 11.0]
    assert stack.metadata["poses"][2]["X"] == 0.5
    assert cam.remaining() == 2 and cam.exposure_ms() == 12.0
    with pytest.raises(RunFileError, match="asked 3 frames, 2 remain; call rewind"):
        cam.grab(3)
    cam.grab(2)
    cam.rewind()
    # bit-exact: integer frame files: exact
    np.testing.assert_array_equal(cam.grab(1).frames[0], frames["f0.npy"])


def test_frames_for_pose(recording):
    directory, frames = recording
    cam = FrameFileCamera(directory)
    cam.connect()
    assert len(cam.poses()) == 3
    stack = cam.frames_for_pose({"X": 1.0, "V": 0.5})
    assert len(stack) == 2
    # bit-exact: integer frame files: exact
    np.testing.assert_array_equal(stack.frames[0], frames["f4.tif"])
    np.testing.assert_array_equal(stack.frames[1], frames["f5.fits"])
    assert stack.metadata["exposure_ms"] == 12.0
    assert len(cam.frames_for_pose({"X": 1.00005}, tol_mm=1e-4)) == 2
    with pytest.raises(RunFileError, match="no frame recorded at pose"):
        cam.frames_for_pose({"X": 1.01})
    with pytest.raises(ValueError, match="unknown stage axes"):
        cam.frames_for_pose({"Q": 0.0})


def test_roi_crops_the_recorded_window(recording):
    directory, frames = recording
    cam = FrameFileCamera(directory, sensor_size_px=(640, 480))
    cam.connect()
    assert cam.roi() == Roi(0, 0, 640, 480)
    cam.set_roi(Roi(105, 52, 10, 6))
    stack = cam.grab(1)
    assert stack.roi == Roi(105, 52, 10, 6)
    # bit-exact: a crop of integer frames: exact
    np.testing.assert_array_equal(stack.frames[0], frames["f0.npy"][2:8, 5:15])
    cam.set_roi(Roi(0, 0, 10, 10))
    with pytest.raises(RunFileError, match="outside the recorded window"):
        cam.grab(1)


def test_frames_with_different_windows_are_not_stacked(tmp_path):
    np.save(tmp_path / "a.npy", frame(0))
    np.save(tmp_path / "b.npy", frame(1, (10, 10)))
    (tmp_path / "m.csv").write_text("file,X,Y,Z,U,V,W\na.npy,0,0,0,0,0,0\nb.npy,0,0,0,0,0,0\n")
    cam = FrameFileCamera(tmp_path, manifest="m.csv")
    cam.connect()
    with pytest.raises(RunFileError, match="lines 2-3: frames have different windows"):
        cam.grab(2)


def test_a_window_needs_the_sensor_size_first(recording):
    directory, _ = recording
    cam = FrameFileCamera(directory)
    with pytest.raises(DeviceNotConnected, match="call connect"):
        cam.set_roi(Roi(0, 0, 4, 4))
    sized = FrameFileCamera(directory, sensor_size_px=(640, 480))
    sized.set_roi(Roi(600, 400, 40, 80))  # checked against the given size, no connection needed
    with pytest.raises(WindowOutsideSensor, match="640x480 px sensor"):
        sized.set_roi(Roi(600, 400, 41, 80))
