"""The emulators' lifecycle as a context manager."""

from __future__ import annotations

from typing import Self


class Served:
    """Base of an emulator used as a context manager: ``with Emulator(...) as emu:`` starts its
    server thread on entry and stops it, closing every channel, on exit, however the block ends.
    The emulator defines `start` and `stop` (both idempotent)."""

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
