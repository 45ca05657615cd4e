"""Soak: many Modbus transactions against the emulator, no wrong reply, nothing leaked."""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

from drivers.modbus_collimator import ModbusCollimator
from sim_backend.clock import SimClock
from sim_backend.collimator_emulator import CollimatorEmulator


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def soak(col: ModbusCollimator, n_transactions: int) -> float:
    """Alternate set-point writes and read-backs; returns transactions per second."""
    t0 = time.perf_counter()
    for i in range(n_transactions // 2):
        counts = (i * 7919) % 10001
        col.set_intensity(counts / 10000)
        got = round(col.setpoint() * 10000)
        assert got == counts, f"wrong reply at transaction {2 * i + 1}: {got} != {counts}"
    return n_transactions / (time.perf_counter() - t0)


@pytest.mark.parametrize(("link", "n_transactions"), [("tcp", 10_000), ("rtu", 1_000)])
def test_soak(link, n_transactions):
    threads_before = set(threading.enumerate())
    fds_before = open_fds()
    emu = CollimatorEmulator(SimClock(1000.0), warmup_s=0.0)
    with emu:
        if link == "tcp":
            port = emu.serve_tcp()
            col = ModbusCollimator.tcp(port=port, timeout_s=1.0)
        else:
            col = ModbusCollimator.rtu(port=emu.serve_rtu(), timeout_s=1.0)
        with col:
            replies_before = emu.replies_sent
            rate = soak(col, n_transactions)
            assert emu.replies_sent - replies_before == n_transactions
            col.wait_ready(timeout_s=2.0)
            status = col.status()
            assert status.ready and not status.lamp_fault
    print(f"\n{link.upper()}: {n_transactions} transactions, {rate:.0f} transactions/s")
    assert set(threading.enumerate()) == threads_before
    assert open_fds() == fds_before
    if link == "tcp":
        with socket.socket() as probe, pytest.raises(ConnectionRefusedError):
            probe.connect(("127.0.0.1", port))
