"""Serves a byte-stream protocol on a pseudo-terminal and on loopback TCP, from one thread.

A `StreamServer` moves bytes only: whatever a connection sends goes to
``handler(rx, data) -> reply bytes`` with that connection's own buffer `rx` (for a partial
command), and the reply is written back on the same connection. The pty is a `PtyLink` (a
stable path a client opens with pyserial); TCP listens on 127.0.0.1 only. One `PollThread`
serves the pty, the listener and every client. `drop()` models an unplugged cable: TCP
clients are closed, the pty hangs up and a fresh pair appears under the same path.
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Callable

from sim_backend.poll_thread import PollThread
from sim_backend.pty_link import PtyLink

log = logging.getLogger(__name__)

Handler = Callable[[bytearray, bytes], bytes]
CHANNELS = ("pty", "tcp")
_DROP_TIMEOUT_S = 5.0


class StreamServer:
    """One protocol `handler` on a pty named `pty_name` and on TCP ports (see module docstring)."""

    def __init__(self, handler: Handler, name: str, pty_name: str) -> None:
        self._handler = handler
        self._pty_name = pty_name
        self._pty: PtyLink | None = None
        self._pty_rx = bytearray()
        self._listener: socket.socket | None = None
        self._clients: dict[socket.socket, bytearray] = {}
        self._drop_pending: set[str] = set()
        self._drop_done = threading.Event()
        self._thread = PollThread(name, self._handlers, after_poll=self._after_poll)

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Start the server thread (idempotent)."""
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread, close every client, socket, pty and pipe fd. Idempotent."""
        self._thread.stop()
        for conn in list(self._clients):
            conn.close()
        self._clients.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._pty is not None:
            self._pty.close()
            self._pty = None

    def serve_pty(self) -> str:
        """Serve on a raw pseudo-terminal; returns the path a client opens (kept over hang-ups)."""
        if self._pty is None:
            self._pty = PtyLink(name=self._pty_name)
            self._pty_rx.clear()
        self.start()
        self._thread.wake()
        return self._pty.path

    def serve_tcp(self, port: int = 0) -> int:
        """Serve on TCP 127.0.0.1:`port` (0: any free port); returns the real port."""
        if self._listener is None:
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind(("127.0.0.1", port))
            listener.listen(4)
            self._listener = listener
        self.start()
        self._thread.wake()
        return int(self._listener.getsockname()[1])

    def drop(self, channels: set[str]) -> None:
        """Close the TCP clients ("tcp") and/or hang up the pty ("pty"); waits for the thread."""
        if not self._thread.running:
            self._drop(channels)
            return
        self._drop_done.clear()
        self._drop_pending = set(channels)
        self._thread.wake()
        if not self._drop_done.wait(timeout=_DROP_TIMEOUT_S):
            raise RuntimeError("the emulator thread did not drop the connection")

    # ---------------------------------------------------------------- server thread

    def _handlers(self) -> dict[int, Callable[[], None]]:
        handlers: dict[int, Callable[[], None]] = {}
        for conn in self._clients:
            handlers[conn.fileno()] = lambda conn=conn: self._serve_client(conn)
        pty, listener = self._pty, self._listener
        if pty is not None:
            handlers[pty.fileno()] = lambda: self._serve_pty(pty)
        if listener is not None:
            handlers[listener.fileno()] = lambda: self._accept(listener)
        return handlers

    def _after_poll(self) -> None:
        if self._drop_pending:
            self._drop(self._drop_pending)
            self._drop_pending = set()
            self._drop_done.set()

    def _drop(self, channels: set[str]) -> None:
        if "tcp" in channels:
            for conn in list(self._clients):
                conn.close()
            self._clients.clear()
        if "pty" in channels and self._pty is not None:
            self._pty.hang_up()
            self._pty_rx.clear()

    def _serve_pty(self, pty: PtyLink) -> None:
        reply = self._handler(self._pty_rx, pty.read())
        if reply:
            pty.write(reply)

    def _accept(self, listener: socket.socket) -> None:
        conn, _ = listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(1.0)
        self._clients[conn] = bytearray()

    def _serve_client(self, conn: socket.socket) -> None:
        if conn not in self._clients:
            return
        try:
            data = conn.recv(4096)
            if data:
                reply = self._handler(self._clients[conn], data)
                if reply:
                    conn.sendall(reply)
                return
        except OSError as error:
            log.info("%s: TCP client dropped: %s", self._thread.name, error)
        self._clients.pop(conn, None)
        conn.close()
