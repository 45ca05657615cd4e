"""The GCS 2.0 interpreter on its own: bytes in, bytes out, no pty, time set by hand.

Expected replies are written from docs/devices-stage.md (framing, commands, error codes).
"""

from __future__ import annotations

import pytest

from sim_backend.gcs_interpreter import GcsInterpreter
from sim_backend.stage_motion import StageMotion

LIMITS = {"X": (-10.0, 10.0), "Y": (-5.0, 5.0)}
IDN = "(c)2026 PI, C-887 (test), 0, 1.0"


class ManualClock:
    """A clock that stands still until the test moves it (simulated seconds)."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


class Link:
    """One connection: its partial-line buffer and the interpreter behind it."""

    def __init__(self, gcs: GcsInterpreter) -> None:
        self.gcs = gcs
        self.rx = bytearray()

    def __call__(self, data: bytes) -> bytes:
        return self.gcs.feed(self.rx, data)

    def error(self) -> bytes:
        return self(b"ERR?\n")


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def link(clock) -> Link:
    motion = StageMotion(clock, LIMITS, velocity_mm_s=5.0, settle_s=0.05, reference_s=1.0)
    return Link(GcsInterpreter(motion, IDN))


@pytest.fixture
def ready(link, clock) -> Link:
    """Servo on and referenced."""
    assert link(b"SVO X 1 Y 1 Z 1 U 1 V 1 W 1\nFRF\n") == b""
    clock.t += 1.05
    assert link(b"\x07") == b"\xb1\n"
    assert link.error() == b"0\n"
    return link


def test_identify_and_error_register(link) -> None:
    assert link(b"*IDN?\n") == IDN.encode() + b"\n"
    assert link.error() == b"0\n"
    assert link(b"XYZ 1\n") == b""
    assert link.error() == b"2\n"  # unknown command
    assert link.error() == b"0\n"  # reading cleared it


def test_a_command_split_over_reads_and_several_in_one_read(link) -> None:
    assert link(b"*ID") == b""
    assert link(b"N?\nERR?\n\n") == IDN.encode() + b"\n0\n"
    assert link.gcs.command_count == 2  # the empty line is no command


def test_moves_need_servo_and_reference(link, clock) -> None:
    assert link(b"MOV X 1.0\n") == b""
    assert link.error() == b"5\n"
    assert link(b"FRF\n") == b""  # servo off
    assert link.error() == b"5\n"
    link(b"SVO X 1 Y 1 Z 1 U 1 V 1 W 1\nFRF\n")
    assert link(b"\x07") == b"\xb0\n"  # busy referencing
    assert link(b"MOV X 1.0\n") == b""
    assert link.error() == b"5\n"
    assert link(b"FRF? X Y\n") == b"X=0 \nY=0\n"
    clock.t += 1.05
    assert link(b"\x07") == b"\xb1\n"
    assert link(b"FRF?\n") == b"X=1 \nY=1 \nZ=1 \nU=1 \nV=1 \nW=1\n"
    assert link(b"SVO? X Z\n") == b"X=1 \nZ=1\n"


def test_move_moving_mask_position_and_on_target(ready, clock) -> None:
    t0 = clock.t
    assert ready(b"MOV X 3.0 Y 4.0\n") == b""  # 5 mm at 5 mm/s: 1.0 s
    assert ready.error() == b"0\n"
    clock.t = t0 + 0.5
    assert ready(b"\x05") == b"3\n"  # X and Y moving
    assert ready(b"POS? X Y Z\n") == b"X=1.5000000 \nY=2.0000000 \nZ=0.0000000\n"
    assert ready(b"ONT? X\n") == b"X=0\n"
    clock.t = t0 + 1.06
    assert ready(b"\x05") == b"0\n"
    assert ready(b"ONT? X Y\n") == b"X=1 \nY=1\n"
    assert ready(b"MVR X -0.5 W 1.0\n") == b""
    clock.t += 10.0
    assert ready(b"POS? X W\n") == b"X=2.5000000 \nW=1.0000000\n"
    assert ready(b"\x05") == b"0\n"


def test_all_axes_moving_mask_is_hex(ready, clock) -> None:
    ready(b"MOV X 1 Y 1 Z 1 U 1 V 1 W 1\n")
    clock.t += 0.01
    assert ready(b"\x05") == b"3F\n"


def test_limits_vmo_and_refused_moves(ready) -> None:
    assert ready(b"NLM? X Y\n") == b"X=-10.0000000 \nY=-5.0000000\n"
    assert ready(b"PLM? Z U\n") == b"Z=50.0000000 \nU=30.0000000\n"
    assert ready(b"VMO? X 10.0\n") == b"1\n"
    assert ready(b"VMO? X 10.5\n") == b"0\n"
    for command, code in [
        (b"MOV X 11.0\n", b"7\n"),  # outside the soft limits
        (b"MOV Q 1.0\n", b"15\n"),  # invalid axis
        (b"MOV X\n", b"1\n"),  # parameter syntax
        (b"MOV X abc\n", b"1\n"),
        (b"MOV X nan\n", b"1\n"),
        (b"SVO X 2\n", b"1\n"),
        (b"POS? Q\n", b"15\n"),
        (b"VEL 0\n", b"8\n"),
        (b"VEL 26\n", b"8\n"),
        (b"VEL 1 2\n", b"24\n"),
        (b"VEL x\n", b"1\n"),
    ]:
        assert ready(command) == b"", command
        assert ready.error() == code, command
    assert ready(b"POS? X\n") == b"X=0.0000000\n"  # nothing moved


def test_velocity(ready, clock) -> None:
    assert ready(b"VEL?\n") == b"5.0000000\n"
    assert ready(b"VEL 2.5\n") == b""
    assert ready(b"VEL?\n") == b"2.5000000\n"
    t0 = clock.t
    ready(b"MOV X 5.0\n")  # 2 s at 2.5 mm/s
    clock.t = t0 + 1.99
    assert ready(b"\x05") == b"1\n"
    clock.t = t0 + 2.0
    assert ready(b"\x05") == b"0\n"


@pytest.mark.parametrize("command", [b"HLT\n", b"STP\n", b"\x18"])
def test_halt_commands_stop_and_set_error_10(ready, clock, command) -> None:
    t0 = clock.t
    ready(b"MOV X 5.0\n")
    clock.t = t0 + 0.4
    assert ready(command) == b""
    assert ready.gcs.halt_count == 1
    assert ready.error() == b"10\n"
    clock.t = t0 + 5.0
    assert ready(b"POS? X\n") == b"X=2.0000000\n"
    assert ready(b"\x05") == b"0\n"


def test_sai_lists_the_axes(link) -> None:
    assert link(b"SAI?\n") == b"X \nY \nZ \nU \nV \nW\n"


def test_reply_faults(link) -> None:
    gcs = link.gcs
    gcs.inject("garbled", n=1)
    assert link(b"ERR?\n") == bytes([ord("0") ^ 0x80]) + b"\n"
    assert link(b"ERR?\n") == b"0\n"
    gcs.inject("truncated", n=2)
    assert link(b"SAI?\n") == b"X \nY \nZ "  # 17 bytes cut to 8
    assert link(b"ERR?\n") == b"0"  # 2 bytes cut to 1, no LF
    assert link(b"ERR?\n") == b"0\n"
    gcs.inject("no_reply")
    assert link(b"*IDN?\nXYZ\n") == b""  # still executed
    gcs.clear_faults()
    assert link.error() == b"2\n"
    with pytest.raises(ValueError, match="unknown reply fault"):
        gcs.inject("stuck_axis")


def test_error_code_fault_refuses_the_next_set_command_only(ready, clock) -> None:
    ready.gcs.inject("error_code", code=17)
    assert ready(b"POS? X\n") == b"X=0.0000000\n"  # queries still answered
    assert ready(b"HLT\n") == b""  # HLT is never refused
    assert ready.error() == b"10\n"
    assert ready(b"MOV X 1.0\n") == b""
    assert ready.error() == b"17\n"
    clock.t += 5.0
    assert ready(b"POS? X\n") == b"X=0.0000000\n"  # the refused move did nothing
    ready(b"MOV X 1.0\n")
    clock.t += 5.0
    assert ready(b"POS? X\n") == b"X=1.0000000\n"
