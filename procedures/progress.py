"""Progress display of a running procedure: rich (terminal), plain lines (CI/logs) or quiet.

The engine calls, in order: `start`, then per step `step_started`/`step_done` (steps replayed
from disk on a resume come only as ``step_done(..., replayed=True)``), `action` and `message` at
any time, and `finish` once. `action` names what the run does now: "moving", "settling",
"exposing 20 frames", "analysing: registering the grid". Code below the engine (a procedure's
analysis) reports its actions with `report_action`, which reaches the display the engine set
with `reporting_actions` and does nothing outside a run. ETAs use the bench's modelled step
durations as weights and the wall clock of the live steps as scale, so they are right for real
benches and fast simulators alike.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any, Protocol, TextIO

from rich.console import Console, Group, RenderableType
from rich.progress import (
    BarColumn,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
)
from rich.progress import Progress as RichProgressBar
from rich.text import Text


class Progress(Protocol):
    """What the engine reports to."""

    def start(self, title: str, total_steps: int, estimated_s: float) -> None: ...
    def step_started(self, index: int, label: str, estimated_s: float) -> None: ...
    def step_done(self, index: int, estimated_s: float, summary: str, replayed: bool) -> None: ...
    def action(self, text: str) -> None: ...
    def message(self, text: str) -> None: ...
    def finish(self, status: str, message: str) -> None: ...


_ACTION: ContextVar[Callable[[str], None] | None] = ContextVar("progress_action", default=None)


def report_action(text: str) -> None:
    """Tell the run's progress display what happens now (a no-op outside a run)."""
    callback = _ACTION.get()
    if callback is not None:
        callback(text)


@contextmanager
def reporting_actions(callback: Callable[[str], None]) -> Iterator[None]:
    """Inside the block, `report_action(text)` calls `callback(text)` (the engine's hook)."""
    token = _ACTION.set(callback)
    try:
        yield
    finally:
        _ACTION.reset(token)


def format_duration(seconds: float | None) -> str:
    """``h:mm:ss`` (or ``m:ss``); "--:--" when unknown."""
    if seconds is None or seconds != seconds or seconds < 0:
        return "--:--"
    total = int(round(seconds))
    hours, rest = divmod(total, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class EtaTracker:
    """Remaining wall time of the run from modelled step durations and measured wall time."""

    def __init__(self, total_steps: int, estimated_s: float, clock=time.monotonic) -> None:
        self.total_steps = total_steps
        self.estimated_s = estimated_s
        self._clock = clock
        self.t0 = clock()
        self.done_steps = 0
        self.done_estimated_s = 0.0
        self.live_estimated_s = 0.0
        self.live_wall_s = 0.0
        self._step_t0: float | None = None
        self.step_estimated_s = 0.0

    def step_started(self, estimated_s: float) -> None:
        self._step_t0 = self._clock()
        self.step_estimated_s = estimated_s

    def step_done(self, estimated_s: float, replayed: bool) -> None:
        self.done_steps += 1
        self.done_estimated_s += estimated_s
        if not replayed and self._step_t0 is not None:
            self.live_estimated_s += estimated_s
            self.live_wall_s += self._clock() - self._step_t0
        self._step_t0 = None
        self.total_steps = max(self.total_steps, self.done_steps)
        self.estimated_s = max(self.estimated_s, self.done_estimated_s)

    def elapsed_s(self) -> float:
        return self._clock() - self.t0

    def wall_per_model(self) -> float:
        """Measured wall seconds per modelled second (1 before any live step)."""
        if self.live_estimated_s > 0:
            return self.live_wall_s / self.live_estimated_s
        return 1.0

    def run_eta_s(self) -> float:
        remaining = max(0.0, self.estimated_s - self.done_estimated_s)
        eta = remaining * self.wall_per_model()
        if self._step_t0 is not None:  # the current step is under way
            eta -= min(self._clock() - self._step_t0, self.step_estimated_s * self.wall_per_model())
        return max(0.0, eta)

    def step_eta_s(self) -> float | None:
        if self._step_t0 is None:
            return None
        expected = self.step_estimated_s * self.wall_per_model()
        return max(0.0, expected - (self._clock() - self._step_t0))


class QuietProgress:
    """Shows nothing (tests, library use)."""

    def start(self, title: str, total_steps: int, estimated_s: float) -> None:
        pass

    def step_started(self, index: int, label: str, estimated_s: float) -> None:
        pass

    def step_done(self, index: int, estimated_s: float, summary: str, replayed: bool) -> None:
        pass

    def action(self, text: str) -> None:
        pass

    def message(self, text: str) -> None:
        pass

    def finish(self, status: str, message: str) -> None:
        pass


class PlainProgress:
    """One log line per live step: ``[i/N] elapsed ... eta ... | summary`` (non-terminals),
    each action on an indented line before it: ``  step i: exposing 20 frames``."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        self.eta: EtaTracker | None = None
        self._replayed = 0
        self._step: int | None = None

    def _write(self, line: str) -> None:
        self.stream.write(line + "\n")
        self.stream.flush()

    def start(self, title: str, total_steps: int, estimated_s: float) -> None:
        self.eta = EtaTracker(total_steps, estimated_s)
        self._write(
            f"{title}: {total_steps} steps, modelled duration {format_duration(estimated_s)}"
        )

    def step_started(self, index: int, label: str, estimated_s: float) -> None:
        assert self.eta is not None, "start() first"
        self.eta.step_started(estimated_s)
        self._step = index

    def step_done(self, index: int, estimated_s: float, summary: str, replayed: bool) -> None:
        assert self.eta is not None, "start() first"
        self.eta.step_done(estimated_s, replayed)
        self._step = None
        if replayed:
            self._replayed += 1
            return
        if self._replayed:
            self._write(f"resumed: steps 1-{self._replayed} read back from disk")
            self._replayed = 0
        self._write(
            f"[{index}/{self.eta.total_steps}] elapsed {format_duration(self.eta.elapsed_s())} "
            f"eta {format_duration(self.eta.run_eta_s())} | {summary}"
        )

    def action(self, text: str) -> None:
        self._write(f"  step {self._step}: {text}" if self._step is not None else f"  {text}")

    def message(self, text: str) -> None:
        self._write(text)

    def finish(self, status: str, message: str) -> None:
        elapsed = format_duration(self.eta.elapsed_s()) if self.eta else "--:--"
        self._write(f"{status}: {message} (elapsed {elapsed})")


class _EtaColumn(ProgressColumn):
    """ETA of the run (task field kind="run") or of the current step (kind="step")."""

    def __init__(self, owner: RichProgress) -> None:
        super().__init__()
        self.owner = owner

    def render(self, task: Task) -> Text:
        eta = self.owner.eta
        if eta is None:
            return Text("eta --:--")
        seconds = eta.run_eta_s() if task.fields.get("kind") == "run" else eta.step_eta_s()
        return Text(f"eta {format_duration(seconds)}", style="cyan")


class _BarWithSummary(RichProgressBar):
    def __init__(self, owner: RichProgress, *columns: Any, **kwargs: Any) -> None:
        self.owner = owner  # before super(): rich renders once while constructing
        super().__init__(*columns, **kwargs)

    def get_renderables(self) -> list[RenderableType]:
        return [Group(self.make_tasks_table(self.tasks), Text(self.owner.summary, style="dim"))]


class RichProgress:
    """Live terminal display: run bar with ETA, current-step line (its label and current
    action) with ETA, latest summary."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console()
        self.eta: EtaTracker | None = None
        self.summary = ""
        self._step_label = ""
        self._bar: _BarWithSummary | None = None
        self._run_task: Any = None
        self._step_task: Any = None

    def start(self, title: str, total_steps: int, estimated_s: float) -> None:
        self.eta = EtaTracker(total_steps, estimated_s)
        self._bar = _BarWithSummary(
            self,
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.fields[count]}"),
            TimeElapsedColumn(),
            _EtaColumn(self),
            console=self.console,
            transient=False,
        )
        self._run_task = self._bar.add_task(
            title, total=total_steps, kind="run", count=f"0/{total_steps}"
        )
        self._step_task = self._bar.add_task("waiting", total=None, kind="step", count="")
        self._bar.start()

    def step_started(self, index: int, label: str, estimated_s: float) -> None:
        assert self._bar is not None and self.eta is not None, "start() first"
        self.eta.step_started(estimated_s)
        self._step_label = f"step {index}: {label}"
        self._bar.reset(self._step_task, description=self._step_label, total=None)

    def step_done(self, index: int, estimated_s: float, summary: str, replayed: bool) -> None:
        assert self._bar is not None and self.eta is not None, "start() first"
        self.eta.step_done(estimated_s, replayed)
        if not replayed:
            self.summary = summary
        done, total = self.eta.done_steps, self.eta.total_steps
        self._bar.update(self._run_task, completed=done, total=total, count=f"{done}/{total}")
        if not replayed:
            self._bar.update(self._step_task, total=1, completed=1)
        self._step_label = ""

    def action(self, text: str) -> None:
        """Shown on the step line at once (a simulated step may be over before the next
        automatic refresh)."""
        if self._bar is None:
            return
        description = f"{self._step_label} · {text}" if self._step_label else text
        self._bar.update(self._step_task, description=description)
        self._bar.refresh()

    def message(self, text: str) -> None:
        if self._bar is not None:
            self._bar.console.print(text)
        else:
            self.console.print(text)

    def finish(self, status: str, message: str) -> None:
        if self._bar is not None:
            refresher = self._bar.live._refresh_thread  # rich stops it but does not join it
            self._bar.stop()
            if refresher is not None:
                refresher.join(timeout=2.0)
            self._bar = None
        style = {"success": "green", "aborted": "yellow"}.get(status, "red")
        self.console.print(Text(f"{status}: {message}", style=style))


def make_progress(mode: str = "auto", stream: TextIO | None = None) -> Progress:
    """ "rich", "plain", "quiet", or "auto" (rich on a terminal, plain lines otherwise)."""
    out = stream if stream is not None else sys.stdout
    if mode == "auto":
        mode = "rich" if out.isatty() else "plain"
    if mode == "rich":
        return RichProgress(Console(file=out))
    if mode == "plain":
        return PlainProgress(out)
    if mode == "quiet":
        return QuietProgress()
    raise ValueError(f"progress mode {mode!r}: use auto, rich, plain or quiet")
