"""Each injected emulator fault ends in the right typed error, in time, and in a halted stage."""

from __future__ import annotations

import time

import pytest

from drivers.gcs_stage import GcsStage
from sim_backend.clock import SimClock
from sim_backend.stage_emulator import StageEmulator
from station.errors import DeviceError, DeviceFault, DeviceTimeout, ProtocolError

TIMEOUT_S = 0.3
MARGIN_S = 0.25  # resynchronisation (<= 0.1 s), one poll and scheduling slack
LIMITS = {"X": (-10.0, 10.0)}


@pytest.fixture(params=["pty", "tcp"])
def rig(request):
    """(emulator, referenced stage) with a long move of X under way (4.5 s of real time)."""
    emu = StageEmulator(SimClock(1000.0), LIMITS, velocity_mm_s=0.002, seed=1)
    url = emu.serve_pty() if request.param == "pty" else f"socket://127.0.0.1:{emu.serve_tcp()}"
    stage = GcsStage(url, timeout_s=TIMEOUT_S, poll_s=0.005)
    stage.connect()
    stage.reference(timeout_s=5.0)
    stage.move_absolute({"X": 9.0})
    assert emu.is_moving()
    yield emu, stage
    stage.close()
    emu.stop()


def _safe_state_halts(emu: StageEmulator, stage) -> None:
    """`stage.safe_state()` halts the stage: a new HLT, nothing moving, X short of 9.0."""
    halts_before = emu.gcs.halt_count
    stage.safe_state()
    assert emu.gcs.halt_count > halts_before
    assert not emu.is_moving()
    assert emu.commanded_pose()["X"] < 9.0


def _raised(call, error_type: type[DeviceError]) -> DeviceError:
    """The error `call` raises: of type `error_type` exactly, within the timeout (+ margin)."""
    start = time.monotonic()
    with pytest.raises(DeviceError) as info:
        call()
    assert type(info.value) is error_type
    assert time.monotonic() - start <= TIMEOUT_S + MARGIN_S
    return info.value


def test_no_reply(rig) -> None:
    emu, stage = rig
    emu.inject("no_reply")
    error = _raised(stage.position, DeviceTimeout)
    assert "check the cable" in str(error).lower()
    _safe_state_halts(emu, stage)  # HLT is executed, its ERR? is not answered: logged, not raised
    emu.clear_faults()
    # the emulator executed the unanswered ERR? (clearing error 10); answers again now
    assert stage.last_error() == 0


@pytest.mark.parametrize("fault", ["garbled", "truncated"])
def test_bad_reply(rig, fault: str) -> None:
    emu, stage = rig
    emu.inject(fault)
    error = _raised(stage.position, ProtocolError)
    assert "baud rate" in str(error)
    _safe_state_halts(emu, stage)
    assert stage.position()["X"] == pytest.approx(emu.commanded_pose()["X"], abs=1e-9)


def test_error_code(rig) -> None:
    emu, stage = rig
    emu.inject("error_code", code=17)
    error = _raised(lambda: stage.move_relative({"X": -1.0}), DeviceFault)
    assert error.code == 17 and error.meaning == "Parameter out of range"
    assert emu.commanded_pose()["X"] == pytest.approx(9.0)  # the refused move did nothing
    _safe_state_halts(emu, stage)


def test_drop_connection(rig) -> None:
    emu, stage = rig
    emu.inject("drop_connection")
    error = _raised(stage.position, DeviceError)
    assert "lost" in str(error) and "reconnect" in str(error)
    assert not stage.connected
    _safe_state_halts(emu, stage)  # reconnects once, then halts
    assert stage.connected


def test_stuck_axis(rig) -> None:
    emu, stage = rig
    stage.halt()
    stage.set_velocity(5.0)
    emu.inject("stuck_axis", axis="X")
    stage.move_absolute({"X": 2.0})
    error = _raised(lambda: stage.wait_on_target(TIMEOUT_S), DeviceTimeout)
    assert "axes X not on target" in str(error)
    halts = emu.gcs.halt_count
    stage.safe_state()
    assert emu.gcs.halt_count > halts and not emu.is_moving()
    assert all(stage.on_target().values())
