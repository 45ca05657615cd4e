"""One daemon thread that waits on file descriptors with `poll` and runs their handlers.

The device emulators serve their links (pty masters, sockets) from such a thread. Each round
it asks `handlers()` for the current ``{fd: callable}`` map, so links may come and go while it
runs; a handler is called when its fd is readable (or hung up). `wake()` interrupts a wait
from another thread (through a pipe), `after_poll()` runs after every round (for work other
threads ask for), and `stop()` joins the thread and closes the pipe. `poll` has no
FD_SETSIZE limit, unlike `select`.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
from collections.abc import Callable

Handlers = Callable[[], dict[int, Callable[[], None]]]
_JOIN_TIMEOUT_S = 5.0


class PollThread:
    """A restartable poll loop on a daemon thread named `name` (see module docstring).

    `timeout_ms` is the longest wait of one round (wall-clock milliseconds).
    """

    def __init__(
        self,
        name: str,
        handlers: Handlers,
        after_poll: Callable[[], None] | None = None,
        timeout_ms: int = 500,
    ) -> None:
        self.name = name
        self._handlers = handlers
        self._after_poll = after_poll
        self._timeout_ms = int(timeout_ms)
        self._wake_r = self._wake_w = -1
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def running(self) -> bool:
        return self._thread is not None

    def start(self) -> None:
        """Start the thread (idempotent)."""
        if self._thread is not None:
            return
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name=self.name, daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """End the current wait at once (no-op when not running)."""
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"w")

    def stop(self) -> None:
        """Stop and join the thread, close the wake pipe. Idempotent."""
        if self._thread is not None:
            self._stop.set()
            self.wake()
            self._thread.join(timeout=_JOIN_TIMEOUT_S)
            self._thread = None
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def _loop(self) -> None:
        while not self._stop.is_set():
            handlers = self._handlers()
            poller = select.poll()
            poller.register(self._wake_r, select.POLLIN)
            for fd in handlers:
                poller.register(fd, select.POLLIN)
            for fd, _ in poller.poll(self._timeout_ms):
                if fd == self._wake_r:
                    os.read(self._wake_r, 256)
                else:
                    handlers[fd]()
            if self._after_poll is not None:
                self._after_poll()
