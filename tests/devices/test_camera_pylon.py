"""PylonCamera against pylon's own camera emulator (``PYLON_CAMEMU``), and the simulated bench
grabbed through it. Skipped only where pypylon is missing and CI is not set; on CI it must run.
"""

from __future__ import annotations

import importlib.util
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

os.environ["PYLON_CAMEMU"] = "2"  # two emulated cameras, read at every enumeration

try:
    import pypylon.pylon  # noqa: F401
except ImportError:
    if os.environ.get("CI"):
        raise
    pytest.skip("pypylon is not installed: pip install -e '.[pylon]'", allow_module_level=True)

from drivers.camera_pylon import PylonCamera, list_cameras, pixel_format_for
from procedures.base import Param, Procedure
from procedures.engine import run_procedure
from procedures.steps import Acquire
from station.app.cli import main
from station.app.runner import run_single
from station.config import load_config_text
from station.devices import Camera, Roi
from station.errors import DeviceError, DeviceNotConnected, DeviceTimeout, WindowOutsideSensor
from station.runfile import Run

REPO = Path(__file__).resolve().parents[2]
FIRST, SECOND = "0815-0000", "0815-0001"


def _engine_fakes():
    """tests/engine/fakes.py (the engine's fake bench), loaded by path."""
    spec = importlib.util.spec_from_file_location("engine_fakes", REPO / "tests/engine/fakes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def camera():
    cam = PylonCamera(serial=SECOND, bit_depth=12, grab_timeout_s=0.5)
    cam.connect()
    yield cam
    cam.close()


def test_enumerate_lists_the_emulated_cameras():
    cameras = list_cameras()
    assert [c["serial"] for c in cameras] == [FIRST, SECOND]
    assert {c["device_class"] for c in cameras} == {"BaslerCamEmu"}


def test_open_by_serial_gives_model_serial_and_firmware(camera):
    assert isinstance(camera, Camera)
    info = camera.describe()
    assert (info["model"], info["serial"], info["firmware"]) == ("Emulation", SECOND, "1.1")
    assert f"Emulation serial {SECOND} firmware 1.1" in camera.identify()
    assert (camera.width_px, camera.height_px) == (4096, 4096)


def test_camera_choice_errors_list_what_was_found():
    with pytest.raises(DeviceError, match=f"no pylon camera with serial 9999.*{FIRST}"):
        PylonCamera(serial="9999").connect()
    with pytest.raises(DeviceError, match="no pylon camera with user name 'left'.*" + SECOND):
        PylonCamera(user_name="left").connect()
    with pytest.raises(DeviceError, match="2 pylon cameras match any camera.*camera.serial"):
        PylonCamera().connect()


@pytest.mark.parametrize(
    ("bit_depth", "expected"), [(10, "Mono10"), (12, "Mono12"), (14, "Mono16"), (16, "Mono16")]
)
def test_pixel_format_follows_the_sensor_bit_depth(bit_depth, expected):
    cam = PylonCamera(serial=FIRST, bit_depth=bit_depth)
    cam.connect()
    try:
        assert cam.feature("PixelFormat") == cam.pixel_format == expected
        assert cam.bit_depth == int(expected[4:])
        cam.set_roi(Roi(0, 0, 64, 16))
        assert cam.grab(1).frames.max() < 2**cam.bit_depth
    finally:
        cam.close()


def test_a_refused_pixel_format_is_named():
    cam = PylonCamera(serial=FIRST, pixel_format="Mono14")
    with pytest.raises(DeviceError, match="refuses pixel format Mono14.*Mono10, Mono12, Mono16"):
        cam.connect()
    with pytest.raises(DeviceError, match="no unpacked mono format of 12 bits.*8-bit"):
        pixel_format_for(12, ("Mono8", "RGB8Packed"))


def test_exposure_and_gain_round_trip(camera):
    camera.set_exposure_ms(2.5)
    assert camera.exposure_ms() == pytest.approx(2.5, abs=1e-6)
    assert camera.feature("ExposureTimeAbs") == pytest.approx(2500.0)
    camera.set_gain(2.0)
    assert camera.feature("Gain") == pytest.approx(20 * np.log10(2.0), abs=1e-6)
    with pytest.raises(
        DeviceError, match=r"ExposureTimeAbs in \[100, 3e\+06\] us.*camera.exposure_ms"
    ):
        camera.set_exposure_ms(1e6)
    with pytest.raises(DeviceError, match=r"Gain in \[0, .*camera.gain"):
        camera.set_gain(0.5)


def test_roi_round_trip_and_refusal(camera):
    camera.set_roi(Roi(10, 20, 64, 32))
    assert camera.roi() == Roi(10, 20, 64, 32)
    assert camera.grab(2).frames.shape == (2, 32, 64)
    with pytest.raises(WindowOutsideSensor, match="not inside the 4096x4096 px sensor"):
        camera.set_roi(Roi(4090, 0, 64, 32))
    assert camera.roi() == Roi(10, 20, 64, 32)
    camera.set_roi(None)
    assert camera.roi() == Roi(0, 0, 4096, 4096)


def test_grab_n_frames_with_timestamps_and_metadata(camera):
    camera.set_roi(Roi(0, 0, 48, 24))
    camera.set_exposure_ms(1.0)
    t0 = time.time()
    stack = camera.grab(5)
    assert stack.frames.shape == (5, 24, 48) and stack.frames.dtype == np.uint16
    assert stack.roi == Roi(0, 0, 48, 24)
    assert t0 <= stack.timestamps_s[0] and np.all(np.diff(stack.timestamps_s) > 0)
    meta = stack.metadata
    assert (meta["pixel_format"], meta["camera_serial"], meta["exposure_ms"]) == (
        "Mono12",
        SECOND,
        pytest.approx(1.0),
    )
    assert "temperature_c" in meta and meta["temperature_c"] is None  # the emulator has none
    assert np.all(np.diff(meta["camera_frame_numbers"]) == 1)


def test_frames_from_an_image_file_are_bit_exact_in_mono16(tmp_path):
    image = np.random.default_rng(12).integers(0, 65536, (40, 70), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "frame.tiff"), image)
    cam = PylonCamera(serial=FIRST, pixel_format="Mono16")
    cam.connect()
    try:
        cam.set_feature("TestImageSelector", "Off")
        cam.set_feature("ImageFileMode", "On")
        cam.set_feature("ImageFilename", str(tmp_path / "frame.tiff"))
        cam.set_roi(Roi(30, 10, 40, 30))
        stack = cam.grab(2)
        # bit-exact: integer frames from a file: exact
        assert np.array_equal(stack.frames[0], image[10:40, 30:70])
        assert np.array_equal(stack.frames[1], image[10:40, 30:70])
    finally:
        cam.close()


def test_no_frame_within_the_timeout_is_a_device_timeout(camera):
    camera.set_roi(Roi(0, 0, 32, 32))
    camera.set_exposure_ms(1.0)
    camera.set_feature("TriggerSelector", "FrameStart")
    camera.set_feature("TriggerMode", "On")  # waits for a software trigger that never comes
    camera.set_feature("TriggerSource", "Software")
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="no frame 1 of 3 within 501 ms.*trigger mode"):
        camera.grab(3)
    assert 0.45 < time.monotonic() - t0 < 3.0
    camera.set_feature("TriggerMode", "Off")
    assert len(camera.grab(2)) == 2  # grabbing stopped cleanly; the camera still works


def test_not_connected_is_typed_and_close_then_reopen_works():
    cam = PylonCamera(serial=FIRST)
    with pytest.raises(DeviceNotConnected):
        cam.grab(1)
    cam.connect()
    cam.close()
    with pytest.raises(DeviceNotConnected):
        cam.roi()
    cam.connect()  # the device was released: it opens again
    try:
        cam.set_roi(Roi(0, 0, 16, 16))
        assert len(cam.grab(1)) == 1
    finally:
        cam.close()


class WindowSeries(Procedure):
    """Steps of a few frames in one window; after step `kill_after` the test hook runs."""

    name = "pylon-series"
    n_steps = Param(4, minimum=1, maximum=20, unit="steps", help="steps")
    kill_after = Param(2, minimum=0, maximum=20, unit="steps", help="hook after this step")

    def __init__(self, hook=None, **values):
        super().__init__(**values)
        self.hook = hook

    def plan(self, bench):
        for k in range(1, self.n_steps + 1):
            slow = k > self.kill_after
            record = yield Acquire(
                f"series {k}",
                pose=None,
                frames=2,
                roi=Roi(8, 8, 32, 32),
                exposure_ms=2000.0 if slow else 1.0,
                meta={"k": k},
            )
            if record is not None and k == self.kill_after and self.hook is not None:
                self.hook()

    def analyze(self, run):
        return {"n_steps": run.n_steps}


def test_camera_destroyed_mid_run_fails_the_run_naming_it_and_keeps_data(tmp_path):
    bench = _engine_fakes().FakeBench()
    camera = PylonCamera(serial=FIRST, grab_timeout_s=2.0)
    camera.connect()
    bench.camera = camera
    bench.describe = lambda: {"camera": camera.identify()}
    pylon_device = camera._cam  # the SDK object the driver holds: destroyed under it

    def destroy_soon():
        threading.Timer(0.3, pylon_device.DestroyDevice).start()

    try:
        outcome = run_procedure(WindowSeries(hook=destroy_soon), bench, tmp_path / "run")
    finally:
        camera.close()  # a camera that is gone closes without raising
    assert outcome.status == "failed"
    assert outcome.device == "camera"
    assert f"Basler Emulation ({FIRST}) disappeared during frame 1 of 2" in outcome.message
    run = Run.open(tmp_path / "run")
    assert run.status() == "failed"
    steps = list(run.steps())
    assert [s.meta["k"] for s in steps] == [1, 2]
    for step in steps:
        assert step.frames.shape == (2, 32, 32)
        assert step.camera_meta["camera_serial"] == FIRST
        assert step.camera_meta["temperature_c"] is None  # recorded with every step


# ---------------------------------------------------------------- simulated bench via pylon

REDUCED = {
    "scan": "grid",
    "reference.steps_per_pixel": 2,
    "reference.frames_per_position": 2,
    "dark_frames": 2,
    "frames_per_position": 2,
    "step_px": 0.5,
    "span_x_px": 1.0,
    "span_y_px": 0.0,
    "algorithms": "cog,gauss",
}


def _cao_config(backend: str):
    text = (REPO / "station/configs/sim-cao2019.toml").read_text()
    assert '[camera]\nbackend = "sim"' in text
    return load_config_text(
        text.replace('[camera]\nbackend = "sim"', f'[camera]\nbackend = "{backend}"')
    )


@pytest.mark.slow
def test_simulated_bench_through_pylon_gives_the_same_frames_and_results(tmp_path):
    """Acquisition takes a few seconds; the two ePSF analyses (one per run) take the rest."""
    runs = {}
    for backend in ("sim", "pylon"):
        runs[backend] = Run.open(
            run_single(
                "scurve",
                _cao_config(backend),
                tmp_path / backend,
                dict(REDUCED),
                name="sc",
                progress_mode="quiet",
                report=False,
            )
        )
    sim, pylon = runs["sim"], runs["pylon"]
    assert sim.status() == pylon.status() == "success"
    assert sim.n_steps == pylon.n_steps > 5
    for mine, ref in zip(pylon.steps(), sim.steps(), strict=True):
        assert mine.frames.dtype == ref.frames.dtype == np.uint16
        # bit-exact: the same keyed uint16 frames on one machine, through pylon: exact by design
        assert mine.frames.tobytes() == ref.frames.tobytes(), f"step {mine.index} frames differ"
        assert mine.roi == ref.roi
        assert mine.camera_meta["pixel_format"] == "Mono16"
        assert mine.camera_meta["truth_x_px"] == ref.camera_meta["truth_x_px"]
    results = {"sim": sim.read_results(), "pylon": pylon.read_results()}
    # the equipment list names the camera each run used: pylon's emulator is another device
    equipment = {k: r["scurve"]["uncertainty"].pop("equipment") for k, r in results.items()}
    cameras = {k: e["devices"][2]["identity"] for k, e in equipment.items()}
    assert cameras["pylon"] == f"{pylon.header['bench']['camera']}"
    assert "Basler Emulation" in cameras["pylon"] and cameras["pylon"].endswith(cameras["sim"])
    assert results["pylon"] == results["sim"]
    assert "Basler Emulation" in pylon.header["bench"]["camera"]


def test_station_check_reports_model_serial_and_firmware(tmp_path):
    text = (REPO / "station/configs/sim-cao2019.toml").read_text()
    path = tmp_path / "bench.toml"
    path.write_text(text.replace('[camera]\nbackend = "sim"', '[camera]\nbackend = "pylon"'))
    result = CliRunner().invoke(main, ["check", "--config", str(path)])
    assert result.exit_code == 0, result.output
    rows = [line.split("│") for line in result.output.splitlines() if line.count("│") >= 3]
    first = next(i for i, cells in enumerate(rows) if cells[1].strip() == "camera")
    camera_cells = " ".join(cells[2].strip() for cells in rows[first:])
    assert f"Basler Emulation serial {FIRST} firmware 1.1" in camera_cells
