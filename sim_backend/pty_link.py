"""Pseudo-terminal links for device emulators.

A `PtyLink` is a raw pty pair: the emulator reads and writes the master side, a
client (pyserial) opens `path` as if it were a serial port. Rules learnt the hard way
(see /work/shared/docs/DEPENDENCIES.md):

- `tty.setraw` the slave at once: a fresh pty echoes and turns LF into CRLF.
- Keep the slave fd open in the emulator, or reads on the master fail with EIO each
  time the client closes the port.

`path` is a stable symlink to the current slave (like ``/dev/serial/by-id/...``), so
`hang_up()` can model an unplugged cable: the old pair is closed (the client's next read
or write fails) and a fresh pair appears under the same `path` for a reconnect.
The master fd is non-blocking: bytes written while nobody reads are dropped once the
pty buffer is full, as on a serial line with nothing attached.

A `PtyNullModem` is two `PtyLink`s bridged by a `PollThread` that copies bytes both ways:
a null-modem cable between a server that opens a serial port itself (pymodbus) and a client.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
import tty
from collections.abc import Callable

from sim_backend.poll_thread import PollThread


class PtyLink:
    """A raw pseudo-terminal pair with a stable client path (see module docstring)."""

    def __init__(self, name: str = "tty0") -> None:
        self._dir = tempfile.mkdtemp(prefix="ptylink-")
        self.path = os.path.join(self._dir, name)
        self._master_fd = -1
        self._slave_fd = -1
        self.slave_name = ""
        self._open_pair()

    def _open_pair(self) -> None:
        master_fd, slave_fd = os.openpty()
        tty.setraw(slave_fd)
        os.set_blocking(master_fd, False)
        self._master_fd, self._slave_fd = master_fd, slave_fd
        self.slave_name = os.ttyname(slave_fd)
        tmp = self.path + ".new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self.slave_name, tmp)
        os.replace(tmp, self.path)

    def _close_pair(self) -> None:
        for fd in (self._master_fd, self._slave_fd):
            if fd >= 0:
                os.close(fd)
        self._master_fd = self._slave_fd = -1

    @property
    def closed(self) -> bool:
        return self._master_fd < 0

    def fileno(self) -> int:
        """The master fd (for `select`)."""
        return self._master_fd

    def read(self, max_bytes: int = 4096) -> bytes:
        """Bytes the client wrote, without blocking; b"" if none."""
        try:
            return os.read(self._master_fd, max_bytes)
        except BlockingIOError:
            return b""
        except OSError as error:
            if error.errno == errno.EIO:  # no client side at the moment
                return b""
            raise

    def write(self, data: bytes) -> int:
        """Send `data` to the client; returns the bytes accepted (the rest is dropped if full)."""
        sent = 0
        while sent < len(data):
            try:
                sent += os.write(self._master_fd, data[sent:])
            except BlockingIOError:
                break
            except OSError as error:
                if error.errno == errno.EIO:
                    break
                raise
        return sent

    def hang_up(self) -> None:
        """Close the pair (the client sees a dead port) and open a fresh one at `path`."""
        self._close_pair()
        self._open_pair()

    def close(self) -> None:
        """Close both fds and remove the symlink directory. Idempotent."""
        self._close_pair()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> PtyLink:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class PtyNullModem:
    """Two raw pty pairs bridged by a copying thread: a null-modem cable.

    The server opens `server_path`, the client opens `client_path` (the ``/dev/pts/N`` slaves).
    Bytes one side writes are copied to the other as they arrive.
    """

    def __init__(self) -> None:
        self._server = PtyLink(name="ttyServer")
        self._client = PtyLink(name="ttyClient")
        self.server_path = self._server.slave_name
        self.client_path = self._client.slave_name
        self._thread = PollThread("pty-null-modem", self._handlers)
        self._thread.start()

    def _handlers(self) -> dict[int, Callable[[], None]]:
        server, client = self._server, self._client
        return {
            server.fileno(): lambda: client.write(server.read()),
            client.fileno(): lambda: server.write(client.read()),
        }

    def close(self) -> None:
        """Stop the copying thread and close both pairs."""
        self._thread.stop()
        self._server.close()
        self._client.close()
