"""Soak: thousands of mixed GCS commands through the emulator, no desync and no leaks.

Run with ``pytest -s`` to see the transactions per second.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from drivers.gcs_stage import GcsStage
from sim_backend.clock import SimClock
from sim_backend.stage_emulator import StageEmulator
from station.errors import DeviceFault

LIMITS = {"X": (-5.0, 5.0), "Y": (-5.0, 5.0), "Z": (-2.0, 2.0)}
RES_MM = 1e-5


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def _grid(value: float) -> float:
    return round(value / RES_MM) * RES_MM


def _soak(channel: str, n_commands: int) -> float:
    """Run mixed operations until the emulator counted `n_commands`; return commands per second."""
    emu = StageEmulator(SimClock(10000.0), LIMITS, seed=11)
    port = 0
    try:
        if channel == "pty":
            url = emu.serve_pty()
        else:
            port = emu.serve_tcp()
            url = f"socket://127.0.0.1:{port}"
        stage = GcsStage(url, timeout_s=1.0, poll_s=0.001)
        stage.connect()
        stage.reference(timeout_s=5.0)
        rng = np.random.default_rng(5)
        target = dict.fromkeys("XYZUVW", 0.0)
        velocity = 5.0
        start_count, start = emu.gcs.command_count, time.perf_counter()
        while emu.gcs.command_count - start_count < n_commands:
            op = int(rng.integers(10))
            if op == 0:
                target["X"] = _grid(float(rng.uniform(-4.0, 4.0)))
                target["Y"] = _grid(float(rng.uniform(-4.0, 4.0)))
                stage.move_absolute({"X": target["X"], "Y": target["Y"]})
                stage.wait_on_target(timeout_s=2.0)
                pos = stage.position()
                assert all(abs(pos[a] - target[a]) < 1e-6 for a in target), (pos, target)
            elif op == 1:
                delta = _grid(float(rng.uniform(-0.01, 0.01)))
                stage.move_relative({"Z": delta})
                target["Z"] = _grid(target["Z"] + delta)
            elif op == 2:
                with pytest.raises(DeviceFault) as info:
                    stage.move_absolute({"X": 6.0})
                assert info.value.code == 7
            elif op == 3:
                assert set(stage.on_target()) == set("XYZUVW")
            elif op == 4:
                assert set(stage.moving_axes()) == set("XYZUVW")
            elif op == 5:
                assert stage.is_ready()
            elif op == 6:
                velocity = float(rng.choice([2.0, 5.0, 10.0]))
                stage.set_velocity(velocity)
                assert stage.velocity() == velocity
            elif op == 7:
                assert stage.identify() == emu.gcs.idn
            elif op == 8:
                assert stage.can_move({"Y": 1.0}) and not stage.can_move({"Y": 5.5})
            else:
                assert stage.last_error() == 0
        rate = (emu.gcs.command_count - start_count) / (time.perf_counter() - start)
        stage.safe_state()
        stage.close()
    finally:
        emu.stop()
    if port:
        with pytest.raises(ConnectionRefusedError), socket.create_connection(("127.0.0.1", port)):
            pass
    return rate


@pytest.mark.parametrize(("channel", "n_commands"), [("pty", 10_000), ("tcp", 5_000)])
def test_soak(channel: str, n_commands: int) -> None:
    fds, threads = _open_fds(), threading.active_count()
    rate = _soak(channel, n_commands)
    print(f"\nstage soak over {channel}: {n_commands} commands, {rate:.0f} transactions/s")
    assert _open_fds() == fds
    assert threading.active_count() == threads
