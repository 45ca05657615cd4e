"""The simulator clock.

Simulated devices model durations (motion, settling, exposure, lamp warm-up) in
*simulated seconds*. The clock runs `time_scale` times faster than the wall
clock: with ``time_scale = 100`` a 2 s move takes 20 ms of real time, while the
modelled lab duration (``now()``) still advances by 2 s. Thread-safe.
"""

from __future__ import annotations

import threading
import time


class SimClock:
    """Simulated time in seconds, advancing `time_scale` x faster than real time."""

    def __init__(self, time_scale: float = 1.0) -> None:
        if time_scale <= 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.time_scale = float(time_scale)
        self._t0_real = time.monotonic()
        self._lock = threading.Lock()

    def now(self) -> float:
        """Simulated seconds since the clock was made."""
        with self._lock:
            return (time.monotonic() - self._t0_real) * self.time_scale

    def real_seconds(self, sim_seconds: float) -> float:
        """Wall-clock seconds that `sim_seconds` of simulated time take."""
        return max(0.0, sim_seconds) / self.time_scale

    def sleep(self, sim_seconds: float) -> None:
        """Block for `sim_seconds` of simulated time."""
        if sim_seconds > 0:
            time.sleep(sim_seconds / self.time_scale)

    def sleep_until(self, t_sim: float) -> None:
        """Block until the simulated time reaches `t_sim`."""
        self.sleep(t_sim - self.now())
