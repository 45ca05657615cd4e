"""GcsStage against a scripted transport: (bytes sent, bytes replied) pairs, PyMeasure style."""

from __future__ import annotations

import threading
import time

import pytest
import serial

from drivers import gcs_stage
from drivers.gcs_stage import GcsStage
from station.errors import (
    DeviceError,
    DeviceFault,
    DeviceNotConnected,
    DeviceTimeout,
    ProtocolError,
)

TIMEOUT_S = 0.2
MARGIN_S = 0.25  # resynchronisation (<= 0.1 s) plus scheduling slack
ALL_AXES = b"X Y Z U V W"


class ScriptedPort:
    """A fake pyserial port: each write must match the script; its reply is then readable."""

    def __init__(self, script: list[tuple[bytes, bytes]]) -> None:
        self.script = list(script)
        self.rx = bytearray()
        self.timeout = 0.02
        self.closed = False
        self.fail_writes = False
        self._lock = threading.Lock()

    def write(self, data: bytes) -> int:
        if self.fail_writes:
            raise serial.SerialException("write failed: [Errno 5] Input/output error")
        assert self.script, f"unexpected write {data!r}"
        expected, reply = self.script.pop(0)
        assert data == expected, f"sent {data!r}, script expects {expected!r}"
        with self._lock:
            self.rx += reply
        return len(data)

    @property
    def in_waiting(self) -> int:
        with self._lock:
            return len(self.rx)

    def read(self, size: int = 1) -> bytes:
        with self._lock:
            if self.rx:
                out = bytes(self.rx[:size])
                del self.rx[:size]
                return out
        time.sleep(self.timeout)
        return b""

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def make_stage(monkeypatch: pytest.MonkeyPatch):
    """make_stage(script) -> (connected GcsStage, port, transcript lines)."""

    def make(script: list[tuple[bytes, bytes]], **kw):
        port = ScriptedPort([(b"ERR?\n", b"0\n"), *script])
        opened: dict = {}

        def fake_serial_for_url(url: str, **options):
            opened.update(options, url=url)
            return port

        monkeypatch.setattr(gcs_stage.serial, "serial_for_url", fake_serial_for_url)
        lines: list[str] = []
        stage = GcsStage(
            "socket://127.0.0.1:50000", timeout_s=TIMEOUT_S, transcript=lines.append, **kw
        )
        stage.connect()
        assert opened["url"] == "socket://127.0.0.1:50000"
        assert opened["baudrate"] == 115200
        return stage, port, lines

    return make


def test_identify_and_the_connect_error_check(make_stage) -> None:
    stage, port, lines = make_stage([(b"*IDN?\n", b"(c)2026 PI, C-887, 0, 1.0\n")])
    assert stage.identify() == "(c)2026 PI, C-887, 0, 1.0"
    assert not port.script
    directions = [line.split(" ", 2)[1] for line in lines]
    assert directions == [">>", "<<", ">>", "<<"]
    assert lines[0].endswith(">> ERR?\\n")
    assert lines[3].endswith("<< (c)2026 PI, C-887, 0, 1.0\\n")
    assert float(lines[0].split()[0]) == pytest.approx(time.time(), abs=60)


def test_multi_line_position_reply(make_stage) -> None:
    reply = b"X=1.2500000 \nY=-2.0000000 \nZ=0.0000000 \nU=0.1000000 \nV=0.0000000 \nW=-0.5\n"
    stage, port, _ = make_stage([(b"POS? " + ALL_AXES + b"\n", reply)])
    assert stage.position() == {"X": 1.25, "Y": -2.0, "Z": 0.0, "U": 0.1, "V": 0.0, "W": -0.5}
    assert not port.script


def test_axis_subset_stage_asks_only_its_axes(make_stage) -> None:
    stage, port, _ = make_stage([(b"ONT? X Y\n", b"X=1 \nY=0\n")], axes=("X", "Y"))
    assert stage.on_target() == {"X": True, "Y": False}
    with pytest.raises(ValueError, match="unknown stage axes"):
        stage.move_absolute({"Z": 1.0})


def _acknowledged(*commands: bytes) -> list[tuple[bytes, bytes]]:
    """The exchanges of set `commands` (no reply), each followed by its ERR? query answered 0."""
    return [pair for command in commands for pair in ((command, b""), (b"ERR?\n", b"0\n"))]


def test_set_commands_are_followed_by_err_query(make_stage) -> None:
    stage, port, _ = make_stage(
        [
            *_acknowledged(b"MOV X 1.5 Y -0.25\n", b"MVR U 0.001\n"),
            *_acknowledged(b"SVO X 1 Y 1 Z 1 U 1 V 1 W 1\n", b"VEL 2.5\n"),
            (b"VEL?\n", b"2.5000000\n"),
        ]
    )
    stage.move_absolute({"X": 1.5, "Y": -0.25})
    stage.move_relative({"U": 0.001})
    stage.set_servo(True)
    stage.set_velocity(2.5)
    assert stage.velocity() == 2.5
    assert not port.script


def test_controller_error_becomes_device_fault(make_stage) -> None:
    stage, _, _ = make_stage([(b"MOV X 99.0\n", b""), (b"ERR?\n", b"7\n")])
    with pytest.raises(DeviceFault) as info:
        stage.move_absolute({"X": 99.0})
    assert info.value.code == 7
    assert info.value.meaning == "Position out of limits"
    assert info.value.device == "stage"
    assert "soft limits" in str(info.value) and "MOV X 99.0" in str(info.value)


def test_single_byte_commands(make_stage) -> None:
    stage, port, lines = make_stage(
        [(b"\x05", b"3\n"), (b"\x05", b"0\n"), (b"\x07", b"\xb0\n"), (b"\x07", b"\xb1\n")]
    )
    assert stage.moving_axes() == {
        "X": True,
        "Y": True,
        "Z": False,
        "U": False,
        "V": False,
        "W": False,
    }
    assert not any(stage.moving_axes().values())
    assert stage.is_ready() is False
    assert stage.is_ready() is True
    assert any(line.endswith(">> \\x05") for line in lines)
    assert any(line.endswith("<< \\xb1\\n") for line in lines)
    assert not port.script


def test_halt_reads_and_clears_error_10(make_stage) -> None:
    stage, port, _ = make_stage(
        [(b"HLT\n", b""), (b"ERR?\n", b"10\n"), (b"STP\n", b""), (b"ERR?\n", b"10\n")]
    )
    stage.halt()
    stage.stop()
    assert not port.script


def test_reference_sequence(make_stage) -> None:
    stage, port, _ = make_stage(
        [
            *_acknowledged(b"SVO X 1 Y 1 Z 1 U 1 V 1 W 1\n", b"FRF\n"),
            (b"\x07", b"\xb0\n"),
            (b"\x07", b"\xb1\n"),
            (b"FRF? " + ALL_AXES + b"\n", b"X=1 \nY=1 \nZ=1 \nU=1 \nV=1 \nW=1\n"),
        ],
        poll_s=0.001,
    )
    stage.reference(timeout_s=1.0)
    assert not port.script


def test_soft_limits_and_vmo(make_stage) -> None:
    stage, port, _ = make_stage(
        [
            (b"NLM? X Y\n", b"X=-10.0 \nY=-5.0\n"),
            (b"PLM? X Y\n", b"X=10.0 \nY=5.0\n"),
            (b"VMO? X 11.0\n", b"0\n"),
        ],
        axes=("X", "Y"),
    )
    assert stage.soft_limits() == {"X": (-10.0, 10.0), "Y": (-5.0, 5.0)}
    assert stage.can_move({"X": 11.0}) is False
    assert not port.script


def test_no_reply_is_a_timeout_within_the_configured_wait(make_stage) -> None:
    stage, _, _ = make_stage([(b"*IDN?\n", b"")])
    start = time.monotonic()
    with pytest.raises(DeviceTimeout) as info:
        stage.identify()
    elapsed = time.monotonic() - start
    assert TIMEOUT_S <= elapsed <= TIMEOUT_S + MARGIN_S
    assert "cable" in str(info.value) and "baud" in str(info.value)


@pytest.mark.parametrize(
    "reply",
    [b"X=1.0 \nY=\xd3\xff\n", b"X=1.0 \nY=", b"X=1.0\n", b"X=1.0 \nY=2.0\nX=3.0\n"],
    ids=["garbled", "truncated", "wrong-axes", "extra-bytes"],
)
def test_bad_replies_are_protocol_errors_and_input_is_resynchronised(make_stage, reply) -> None:
    stage, port, lines = make_stage(
        [(b"POS? X Y\n", reply), (b"POS? X Y\n", b"X=1.0 \nY=2.0\n")], axes=("X", "Y")
    )
    start = time.monotonic()
    with pytest.raises(ProtocolError) as info:
        stage.position()
    assert time.monotonic() - start <= TIMEOUT_S + MARGIN_S
    assert "baud" in str(info.value) and "resynchronised" in str(info.value)
    assert port.in_waiting == 0
    assert stage.position() == {"X": 1.0, "Y": 2.0}


def test_stale_bytes_are_drained_and_logged_before_a_command(make_stage) -> None:
    stage, port, lines = make_stage([(b"ERR?\n", b"0\n")])
    port.rx += b"X=9.0\n"  # late answer of an earlier question
    assert stage.last_error() == 0
    assert any("<< (stale) X=9.0\\n" in line for line in lines)


def test_lost_link_is_device_error_then_not_connected(make_stage) -> None:
    stage, port, _ = make_stage([])
    port.fail_writes = True
    with pytest.raises(DeviceError, match="lost") as info:
        stage.position()
    assert "reconnect" in str(info.value)
    assert port.closed and not stage.connected
    with pytest.raises(DeviceNotConnected, match="connect"):
        stage.position()


def test_safe_state_never_raises_on_a_dead_link(make_stage, monkeypatch) -> None:
    stage, port, _ = make_stage([])
    port.fail_writes = True

    def refuse(url: str, **options):
        raise serial.SerialException(f"could not open port {url}")

    monkeypatch.setattr(gcs_stage.serial, "serial_for_url", refuse)
    stage.safe_state()
    assert not stage.connected


def test_commands_before_connect_are_refused() -> None:
    stage = GcsStage("/dev/does-not-exist", timeout_s=0.1)
    with pytest.raises(DeviceNotConnected):
        stage.identify()
    with pytest.raises(DeviceError, match="cannot open"):
        stage.connect()


def test_transcript_accepts_a_file_object(make_stage, tmp_path, monkeypatch) -> None:
    port = ScriptedPort([(b"ERR?\n", b"0\n"), (b"HLT\n", b""), (b"ERR?\n", b"10\n")])
    monkeypatch.setattr(gcs_stage.serial, "serial_for_url", lambda url, **kw: port)
    path = tmp_path / "stage.log"
    with open(path, "w", encoding="utf-8") as handle:
        stage = GcsStage("/dev/ttyUSB0", timeout_s=TIMEOUT_S, transcript=handle)
        stage.connect()
        stage.halt()
    text = path.read_text().splitlines()
    assert [line.split(" ", 2)[1:] for line in text] == [
        [">>", "ERR?\\n"],
        ["<<", "0\\n"],
        [">>", "HLT\\n"],
        [">>", "ERR?\\n"],
        ["<<", "10\\n"],
    ]
