"""Basler cameras (GigE Vision, USB3 Vision, pylon's camera emulator) through pypylon.

Implements `station.devices.Camera`. pypylon is an optional extra
(``pip install 'star-calibration-station[pylon]'``); without it `connect()` raises a
`DeviceError` saying so.

Conventions
- The camera is chosen by serial number or by user name (GenICam ``DeviceUserID``); with
  neither, the only camera found. Several cameras and no choice -> `DeviceError` listing them.
- Pixel format: an unpacked mono format of at least the sensor's bit depth (``Mono10``,
  ``Mono12``, ``Mono14`` or ``Mono16``; the smallest one the camera offers), or the one named in
  the config. 8-bit formats are never used: they lose the counts the centroids need. A camera
  that does not offer the format -> `DeviceError` naming it and listing what the camera offers.
  `bit_depth` is the chosen format's number of bits; frames are ``uint16`` counts.
- Exposure in ms on the camera's ``ExposureTimeAbs`` (GigE cameras; the one pylon's emulator
  acts on, though it lists both) or else ``ExposureTime`` (SFNC, USB3), both in us. Gain is a
  linear factor (1 = 0 dB) written to ``Gain`` in dB.
- The region of interest is the camera's own (``OffsetX/Y``, ``Width/Height``), read back
  from the device; `width_px` x `height_px` is ``WidthMax`` x ``HeightMax``.
- Timestamps: wall clock (``time.time()``) when each frame arrived. The camera's own tick
  counter, frame numbers and ``DeviceTemperature`` (deg C, None where the camera has none) go
  into `FrameStack.metadata`, which the engine stores with every step.
- Each frame may take exposure + `grab_timeout_s`; longer -> `DeviceTimeout`. A camera that is
  unplugged or destroyed under the driver -> `DeviceError` naming it ("disappeared").
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from station.devices import FrameStack, Roi, check_exposure_ms, check_window
from station.errors import DeviceError, DeviceNotConnected, DeviceTimeout

DEVICE = "camera"
MONO_FORMATS: dict[str, int] = {"Mono10": 10, "Mono12": 12, "Mono14": 14, "Mono16": 16}

log = logging.getLogger(__name__)


def _sdk() -> tuple[Any, Any]:
    """`(pylon, genicam)` modules of pypylon, or `DeviceError` saying how to install them."""
    try:
        from pypylon import genicam, pylon
    except ImportError as error:
        raise DeviceError(
            DEVICE,
            f"the pylon backend needs pypylon ({error}): install it with "
            "`pip install 'star-calibration-station[pylon]'`",
        ) from error
    return pylon, genicam


def pixel_format_for(bit_depth: int, offered: tuple[str, ...]) -> str:
    """The smallest unpacked mono format of at least `bit_depth` bits among `offered`."""
    for name, bits in MONO_FORMATS.items():
        if bits >= bit_depth and name in offered:
            return name
    raise DeviceError(
        DEVICE,
        f"the camera offers no unpacked mono format of {bit_depth} bits or more (it offers "
        f"{', '.join(offered)}): 8-bit frames lose the counts the centroids need; use a camera "
        f"with Mono{max(bit_depth, 10)} or lower sensor.bit_depth to what it delivers",
    )


def list_cameras() -> list[dict[str, str]]:
    """Every camera pylon sees: model, serial, user name, friendly name, device class."""
    pylon, _ = _sdk()
    return [
        {
            "model": info.GetModelName(),
            "serial": info.GetSerialNumber(),
            "user_name": info.GetUserDefinedName(),
            "friendly_name": info.GetFriendlyName(),
            "device_class": info.GetDeviceClass(),
        }
        for info in pylon.TlFactory.GetInstance().EnumerateDevices()
    ]


class PylonCamera:
    """A Basler camera through pypylon (see module docstring; implements the Camera Protocol).

    `serial` or `user_name` choose the camera; `bit_depth` is the sensor's (it chooses the pixel
    format unless `pixel_format` names one); `grab_timeout_s` is the allowance per frame on top
    of the exposure.
    """

    def __init__(
        self,
        *,
        serial: str | None = None,
        user_name: str | None = None,
        name: str = "camera",
        bit_depth: int = 12,
        pixel_format: str | None = None,
        grab_timeout_s: float = 1.0,
    ) -> None:
        if serial and user_name:
            raise ValueError("give serial or user_name, not both")
        if pixel_format is not None and pixel_format not in MONO_FORMATS:
            raise ValueError(f"pixel_format must be one of {sorted(MONO_FORMATS)}")
        if not grab_timeout_s > 0:
            raise ValueError(f"grab_timeout_s must be > 0, got {grab_timeout_s}")
        self.name = name
        self.serial = serial
        self.user_name = user_name
        self.sensor_bit_depth = int(bit_depth)
        self.requested_format = pixel_format
        self.grab_timeout_s = float(grab_timeout_s)
        self.bit_depth = int(bit_depth)
        self.width_px = 0
        self.height_px = 0
        self.pixel_format = ""
        self.label = "pylon camera"
        self.device_class = ""
        self._cam: Any = None
        self._gain = float("nan")

    # ---------------------------------------------------------------- lifecycle
    def connect(self) -> None:
        """Open the chosen camera and set the pixel format (never 8-bit)."""
        pylon, _ = _sdk()
        factory = pylon.TlFactory.GetInstance()
        devices = list(factory.EnumerateDevices())
        info = self._choose(devices)
        self.label = _label(info)
        self.device_class = info.GetDeviceClass()
        with self._errors("opening"):
            cam = pylon.InstantCamera(factory.CreateDevice(info))
            cam.Open()
        self._cam = cam
        try:
            self._set_pixel_format()
            self.width_px = int(self._get("WidthMax"))
            self.height_px = int(self._get("HeightMax"))
        except DeviceError:
            self.close()
            raise

    def close(self) -> None:
        """Stop grabbing, close and release the device; a camera already gone is only logged."""
        cam, self._cam = self._cam, None
        if cam is None:
            return
        _, genicam = _sdk()
        try:
            if cam.IsGrabbing():
                cam.StopGrabbing()
            cam.Close()
        except genicam.GenericException as error:
            log.warning("closing %s: %s", self.label, error)
        finally:
            cam.DestroyDevice()

    def identify(self) -> str:
        """Model, serial and firmware, as `station check` shows them."""
        info = self.describe()
        return (
            f"{info['vendor']} {info['model']} serial {info['serial']} firmware "
            f"{info['firmware']} ({info['device_class']}, {self.pixel_format})"
        )

    def describe(self) -> dict[str, str]:
        """Vendor, model, serial, firmware, user name and device class of the open camera."""
        cam = self._require()
        info = cam.GetDeviceInfo()
        return {
            "vendor": info.GetVendorName(),
            "model": info.GetModelName(),
            "serial": info.GetSerialNumber(),
            "firmware": str(self._get_optional("DeviceFirmwareVersion") or "unknown"),
            "user_name": info.GetUserDefinedName(),
            "device_class": info.GetDeviceClass(),
        }

    # ---------------------------------------------------------------- settings
    def set_exposure_ms(self, exposure_ms: float) -> None:
        exposure_us = check_exposure_ms(exposure_ms) * 1e3
        self._set_in_range(self._exposure_feature(), exposure_us, "exposure_ms", "us")

    def exposure_ms(self) -> float:
        """Exposure read back from the camera (ms)."""
        return float(self._get(self._exposure_feature())) * 1e-3

    def set_gain(self, gain: float) -> None:
        """Gain as a linear factor (1 = 0 dB), written to the camera's ``Gain`` (dB)."""
        if not gain > 0:
            raise ValueError(f"gain must be > 0 (a linear factor), got {gain}")
        self._set_in_range("Gain", 20.0 * math.log10(gain), "gain", "dB")
        self._gain = float(gain)

    def temperature_c(self) -> float | None:
        """``DeviceTemperature`` in deg C, None where the camera has no such feature."""
        value = self._get_optional("DeviceTemperature")
        return None if value is None else float(value)

    def set_roi(self, roi: Roi | None) -> None:
        """Set the camera's window (None: the full sensor); read back and checked."""
        self._require()
        if roi is None:
            roi = Roi(0, 0, self.width_px, self.height_px)
        check_window(roi, self.width_px, self.height_px, self.name)
        with self._errors("setting the region of interest"):
            self._set("OffsetX", 0)
            self._set("OffsetY", 0)
            self._set("Width", roi.width)
            self._set("Height", roi.height)
            self._set("OffsetX", roi.col0)
            self._set("OffsetY", roi.row0)
        if self.roi() != roi:
            raise DeviceError(
                DEVICE,
                f"{self.label} set the window to {self.roi()} when asked for {roi}: use offsets "
                f"and sizes that are multiples of its increments (Width {self._inc('Width')}, "
                f"OffsetX {self._inc('OffsetX')}, Height {self._inc('Height')}, "
                f"OffsetY {self._inc('OffsetY')} px)",
            )

    def roi(self) -> Roi:
        return Roi(
            int(self._get("OffsetX")),
            int(self._get("OffsetY")),
            int(self._get("Width")),
            int(self._get("Height")),
        )

    def set_feature(self, feature: str, value: Any) -> None:
        """Write any GenICam feature by name (vendor features, the emulator's image source)."""
        with self._errors(f"setting {feature} = {value!r}"):
            self._set(feature, value)

    def feature(self, feature: str) -> Any:
        """Read any GenICam feature by name."""
        return self._get(feature)

    # ---------------------------------------------------------------- frames
    def grab(self, n_frames: int) -> FrameStack:
        """The next `n_frames` frames, ``uint16 [n, rows, cols]`` of the current window."""
        if n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        pylon, _ = _sdk()
        cam = self._require()
        roi = self.roi()
        exposure_ms = self.exposure_ms()
        temperature_c = self.temperature_c()
        timeout_ms = int(math.ceil(exposure_ms + 1e3 * self.grab_timeout_s))
        frames = np.empty((n_frames, roi.height, roi.width), dtype=np.uint16)
        stamps = np.empty(n_frames)
        ticks: list[int] = []
        numbers: list[int] = []
        with self._errors(f"grabbing {n_frames} frame(s)"):
            cam.StartGrabbingMax(n_frames, pylon.GrabStrategy_OneByOne)
            try:
                for k in range(n_frames):
                    result = cam.RetrieveResult(timeout_ms, pylon.TimeoutHandling_Return)
                    try:
                        self._check_result(result, k, n_frames, timeout_ms)
                        image = result.Array
                        if image.shape != frames.shape[1:] or image.dtype != np.uint16:
                            raise DeviceError(
                                DEVICE,
                                f"{self.label} delivered a {image.dtype} {image.shape} frame for "
                                f"the {roi.width}x{roi.height} {self.pixel_format} window: "
                                "reconnect the camera",
                            )
                        frames[k] = image
                        stamps[k] = time.time()
                        ticks.append(int(result.TimeStamp))
                        numbers.append(int(result.ImageNumber))
                    finally:
                        result.Release()
            finally:
                if self._attached():
                    cam.StopGrabbing()
        metadata = {
            "backend": "pylon",
            "exposure_ms": exposure_ms,
            "gain": self._gain,
            "pixel_format": self.pixel_format,
            "camera_model": cam.GetDeviceInfo().GetModelName(),
            "camera_serial": cam.GetDeviceInfo().GetSerialNumber(),
            "temperature_c": temperature_c,
            "camera_timestamp_ticks": ticks,
            "camera_frame_numbers": numbers,
        }
        return FrameStack(frames=frames, timestamps_s=stamps, roi=roi, metadata=metadata)

    # ---------------------------------------------------------------- helpers
    def _choose(self, devices: list) -> Any:
        """The device info matching the serial / user name (or the only camera)."""
        found = "; ".join(_label(d, with_user=True) for d in devices) or "none"
        if self.serial:
            matches = [d for d in devices if d.GetSerialNumber() == self.serial]
            wanted = f"serial {self.serial}"
        elif self.user_name:
            matches = [d for d in devices if d.GetUserDefinedName() == self.user_name]
            wanted = f"user name {self.user_name!r}"
        else:
            matches, wanted = devices, "any camera"
        if len(matches) == 1:
            return matches[0]
        if not matches:
            raise DeviceError(
                DEVICE,
                f"no pylon camera with {wanted} (found: {found}): check the cable, power and "
                "network, that no other program (pylon Viewer) holds the camera, and "
                "camera.serial / camera.user_name in the config",
            )
        raise DeviceError(
            DEVICE,
            f"{len(matches)} pylon cameras match {wanted} ({found}): set camera.serial or "
            "camera.user_name in the config",
        )

    def _set_pixel_format(self) -> None:
        offered = tuple(self._require().PixelFormat.Symbolics)
        wanted = self.requested_format or pixel_format_for(self.sensor_bit_depth, offered)
        if wanted not in offered:
            usable = ", ".join(f for f in MONO_FORMATS if f in offered) or "none (no 10-16 bit)"
            raise DeviceError(
                DEVICE,
                f"{self.label} refuses pixel format {wanted} (it offers {', '.join(offered)}): "
                f"set camera.pixel_format to one of {usable}",
            )
        with self._errors(f"setting pixel format {wanted}"):
            self._set("PixelFormat", wanted)
        if self._get("PixelFormat") != wanted:
            raise DeviceError(DEVICE, f"{self.label} refuses pixel format {wanted}")
        self.pixel_format = wanted
        self.bit_depth = MONO_FORMATS[wanted]

    def _check_result(self, result: Any, k: int, n: int, timeout_ms: int) -> None:
        if not result.IsValid():
            if not self._attached():
                raise DeviceError(DEVICE, f"{self.label} disappeared during frame {k + 1} of {n}")
            raise DeviceTimeout(
                DEVICE,
                f"{self.label} delivered no frame {k + 1} of {n} within {timeout_ms} ms: check "
                "the trigger mode (TriggerMode On waits for a trigger), the cable, and raise "
                "camera.grab_timeout_s for slow links",
            )
        if not result.GrabSucceeded():
            raise DeviceError(
                DEVICE,
                f"{self.label} frame {k + 1} of {n} failed: {result.ErrorDescription} "
                f"(0x{result.ErrorCode:x}); check the link bandwidth (GigE: jumbo frames, "
                "packet size)",
            )

    def _attached(self) -> bool:
        cam = self._cam
        return cam is not None and cam.IsPylonDeviceAttached() and not cam.IsCameraDeviceRemoved()

    @contextlib.contextmanager
    def _errors(self, what: str) -> Iterator[None]:
        """pylon/GenICam exceptions as typed errors naming the camera."""
        _, genicam = _sdk()
        try:
            yield
        except genicam.TimeoutException as error:
            raise DeviceTimeout(DEVICE, f"{self.label} timed out {what}: {error}") from error
        except genicam.GenericException as error:
            if self._cam is not None and not self._attached():
                raise DeviceError(
                    DEVICE, f"{self.label} disappeared while {what}: check cable and power"
                ) from error
            raise DeviceError(DEVICE, f"{self.label} failed {what}: {error}") from error

    def _require(self) -> Any:
        if self._cam is None:
            raise DeviceNotConnected(DEVICE, "the pylon camera is not open: call connect() first")
        return self._cam

    def _parameter(self, feature: str) -> Any:
        return getattr(self._require(), feature)

    def _get(self, feature: str) -> Any:
        with self._errors(f"reading {feature}"):
            return self._parameter(feature).Value

    def _get_optional(self, feature: str) -> Any:
        """Value of `feature`, None where the camera does not have it (or cannot read it)."""
        _, genicam = _sdk()
        node = self._require().GetNodeMap().GetNode(feature)
        if node is None or not genicam.IsReadable(node):
            return None
        return self._get(feature)

    def _set(self, feature: str, value: Any) -> None:
        self._parameter(feature).Value = value

    def _inc(self, feature: str) -> int:
        return int(self._parameter(feature).Inc)

    def _exposure_feature(self) -> str:
        _, genicam = _sdk()
        nodes = self._require().GetNodeMap()
        for feature in ("ExposureTimeAbs", "ExposureTime"):
            node = nodes.GetNode(feature)
            if node is not None and genicam.IsAvailable(node):
                return feature
        raise DeviceError(
            DEVICE, f"{self.label} has no ExposureTimeAbs or ExposureTime feature: set it by hand"
        )

    def _set_in_range(self, feature: str, value: float, key: str, unit: str) -> None:
        """Write `feature` (in `unit`) after checking its range; `key` is the config key."""
        parameter = self._parameter(feature)
        with self._errors(f"setting {feature}"):
            lo, hi = float(parameter.Min), float(parameter.Max)
            if not lo <= value <= hi:
                raise DeviceError(
                    DEVICE,
                    f"{self.label} takes {feature} in [{lo:g}, {hi:g}] {unit}, asked {value:g} "
                    f"{unit}: change camera.{key}",
                )
            parameter.Value = value


def _label(info: Any, with_user: bool = False) -> str:
    """A camera as an operator recognises it: friendly name, serial, user name."""
    label = info.GetFriendlyName()
    if info.GetSerialNumber() not in label:
        label += f" serial {info.GetSerialNumber()}"
    user = info.GetUserDefinedName()
    return label + (f" user name {user!r}" if with_user and user else "")
