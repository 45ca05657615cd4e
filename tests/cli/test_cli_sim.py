"""`station sim serve` (emulators for external clients) and `station sim render`."""

from __future__ import annotations

import os
import re

import cv2
import numpy as np
import pytest
import serial
from pymodbus.client import ModbusTcpClient

from .conftest import CAO, HE, read_until, station, station_process, stop_process


@pytest.fixture
def served():
    """`station sim serve --duration-s 5` in a subprocess; killed at cleanup if still alive."""
    proc = station_process("sim", "serve", "--config", CAO, "--duration-s", "5")
    yield proc
    stop_process(proc)


def test_sim_serve_speaks_gcs_and_modbus_to_plain_clients_then_stops(served):
    text = read_until(served, "Ctrl-C to stop", timeout_s=30)
    pty_path = re.search(r"pseudo-terminal (\S+)", text).group(1)
    modbus_port = int(re.search(r"Modbus TCP\) on 127\.0\.0\.1:(\d+)", text).group(1))

    with serial.Serial(pty_path, 115200, timeout=2) as link:
        link.write(b"*IDN?\n")
        identity = link.readline().decode()
    assert "Physik Instrumente" in identity and identity.endswith("\n")

    client = ModbusTcpClient("127.0.0.1", port=modbus_port, timeout=2)
    assert client.connect()
    try:
        reply = client.read_input_registers(16, count=8, device_id=1)  # vendor string
        assert not reply.isError(), reply
        vendor = b"".join(r.to_bytes(2, "big") for r in reply.registers).rstrip(b"\0")
        assert vendor == b"SimOptics"
        status = client.read_input_registers(0, count=1, device_id=1)
        assert not status.isError() and not status.registers[0] & 0b10000  # shutter closed
    finally:
        client.close()

    out, err = served.communicate(timeout=30)  # stops by itself after --duration-s
    assert served.returncode == 0, err
    assert "emulators stopped" in out.decode()
    with pytest.raises(ProcessLookupError):  # nothing of its session is left running
        os.killpg(served.pid, 0)
    assert not os.path.exists(pty_path)


def _brightest(path) -> tuple[int, int]:
    image = np.load(path)
    row, col = np.unravel_index(np.argmax(image), image.shape)
    return int(col), int(row)


def test_sim_render_full_frame_puts_the_star_where_asked(tmp_path):
    out = tmp_path / "tmp" / "f.png"
    result = station("sim", "render", "--config", CAO, "--x", "100.3", "--y", "80.7", "--out", out)
    assert result.exit_code == 0, result.output
    png = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    frame = np.load(out.with_suffix(".npy"))
    assert png.dtype == np.uint16 and frame.dtype == np.uint16
    assert png.shape == frame.shape == (256, 256)
    # bit-exact: uint16 PNG round trip: exact
    assert np.array_equal(png, frame)
    x, y = _brightest(out.with_suffix(".npy"))
    assert abs(x - 100) <= 1 and abs(y - 81) <= 1
    assert "256x256 px at (0, 0)" in result.output


def test_sim_render_of_a_large_sensor_writes_a_window_around_the_star(tmp_path):
    out = tmp_path / "h.png"
    result = station("sim", "render", "--config", HE, "--x", "1000.3", "--y", "500.7", "--out", out)
    assert result.exit_code == 0, result.output
    match = re.search(r"(\d+)x(\d+) px at \((\d+), (\d+)\)", result.output)
    width, height, col0, row0 = map(int, match.groups())
    frame = np.load(out.with_suffix(".npy"))
    assert frame.shape == (height, width) == (64, 64)
    # bit-exact: uint16 PNG round trip: exact
    assert np.array_equal(cv2.imread(str(out), cv2.IMREAD_UNCHANGED), frame)
    x, y = _brightest(out.with_suffix(".npy"))
    assert abs(col0 + x - 1000) <= 1 and abs(row0 + y - 501) <= 1


def test_sim_render_refuses_an_unknown_image_type_and_a_lab_config(tmp_path):
    result = station("sim", "render", "--config", CAO, "--x", "1", "--y", "1", "--out",
                     tmp_path / "f.jpg")  # fmt: skip
    assert result.exit_code == 2 and ".png or .tif" in result.stderr
    assert not (tmp_path / "f.npy").exists()
    lab = CAO.parent / "lab-template.toml"
    result = station("sim", "render", "--config", lab, "--x", "1", "--y", "1", "--out",
                     tmp_path / "f.png")  # fmt: skip
    assert result.exit_code == 2 and "[sim] section" in result.stderr
