"""The emulators' lifecycle as a context manager."""

from __future__ import annotations

from typing import Self


class Served:
    """Base of an emulator used as a context manager: ``with Emulator(...) as emu:`` starts its
    server thread on entry (`start`) and stops it, closing every channel, on exit (`stop`)."""

    def start(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
