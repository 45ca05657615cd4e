"""The one engine that runs every procedure's plan: store, checkpoint, resume, abort, safe state.

Per step: ``bench.begin_step(index)`` (the simulated bench keys its randomness by step), execute
the `Acquire`, store ``steps/NNNNNN.npz`` atomically, append a ``checkpoint`` event, report
progress, and send the record back into the plan. Step indices are 1-based everywhere.

However a run ends (plan done, exception, Ctrl-C, SIGTERM) ``bench.safe_state()`` runs before
control returns and a ``stop`` event records ``success | aborted | failed``. After a successful
plan the bench is made safe, then ``procedure.analyze(run)`` writes ``results.json``.
"""

from __future__ import annotations

import hashlib
import signal
import threading
import time
import traceback
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from station.errors import (
    AnalysisError,
    ConfigError,
    DeviceError,
    ProcedureAborted,
    ProtocolError,
    RunFileError,
    StationError,
)
from station.files import json_normalise, utc_now_iso
from station.runfile import (
    EventLog,
    Run,
    StepRecord,
    process_identity,
    software_versions,
)

from .base import Procedure
from .bench_protocol import Bench
from .progress import Progress, QuietProgress, report_action, reporting_actions
from .steps import Acquire, Step


@dataclass(frozen=True)
class DryRunReport:
    """Result of walking a plan without moving anything."""

    n_steps: int
    n_frames: int
    estimated_s: float
    problems: list[str] = field(default_factory=list)

    def summary(self) -> str:
        text = f"{self.n_steps} steps, {self.n_frames} frames, about {self.estimated_s:.0f} s"
        if self.problems:
            text += f"; {len(self.problems)} problem(s)"
        return text


@dataclass(frozen=True)
class RunOutcome:
    """How a run ended. `status`: success | aborted | failed | dry-run."""

    status: str
    run_dir: Path
    n_steps: int
    message: str
    device: str | None = None
    analysis_error: str | None = None
    dry_run: DryRunReport | None = None


_RESERVED_HEADER_KEYS = (
    "format",
    "format_version",
    "procedure",
    "params",
    "config_sha256",
    "software",
    "bench",
    "created_utc",
)


# --------------------------------------------------------------------------- signals
class _AbortGuard:
    """SIGINT/SIGTERM -> `ProcedureAborted` in the main thread, deferred in critical sections.

    After the first abort is raised the guard is disarmed: later signals are only noted, so a
    second Ctrl-C cannot interrupt the safe state or the stop record.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.armed = False
        self.pending: str | None = None
        self._critical = 0
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _AbortGuard:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous if previous is not None else signal.SIG_DFL)
        self._previous.clear()

    def _handle(self, signum: int, frame: object) -> None:
        if self.pending is None:
            self.pending = signal.Signals(signum).name
        if self.armed and not self._critical:
            self._raise()

    def _raise(self) -> None:
        self.armed = False
        raise ProcedureAborted(f"stopped by {self.pending}")

    def arm(self) -> None:
        """Allow aborts; raises at once if a signal came while disarmed."""
        self.armed = True
        if self.pending is not None:
            self._raise()

    def disarm(self) -> None:
        self.armed = False

    @contextmanager
    def critical(self) -> Iterator[None]:
        """No abort inside (storing a step and its checkpoint); a deferred one raises after."""
        self._critical += 1
        try:
            yield
        finally:
            self._critical -= 1
        if self.armed and self.pending is not None and not self._critical:
            self._raise()


# --------------------------------------------------------------------------- dry run
def plan_report(procedure: Procedure, bench: Bench) -> DryRunReport:
    """Walk the plan sending None records: count steps/frames, sum estimates, check poses."""
    n_steps = n_frames = 0
    estimated_s = 0.0
    problems: list[str] = []
    for index, step in enumerate(_walk(procedure, bench, lambda i, s: None), start=1):
        n_steps += 1
        n_frames += step.frames
        estimated_s += float(bench.estimate_step_s(step))
        if step.pose:
            problems.extend(
                f"step {index} ({step.label}): {p}" for p in bench.check_pose(step.pose)
            )
    return DryRunReport(n_steps, n_frames, estimated_s, problems)


def _walk(procedure: Procedure, bench: Bench, produce) -> Iterator[Step]:
    """Drive the plan generator: yield each step, send back ``produce(index, step)``."""
    plan = procedure.plan(bench)
    try:
        step = next(plan)
        index = 0
        while True:
            index += 1
            if not isinstance(step, Acquire):
                raise TypeError(
                    f"{procedure.name}: plan yielded {type(step).__name__}, expected a step "
                    "from procedures.steps"
                )
            yield step
            step = plan.send(produce(index, step))
    except StopIteration:
        return
    finally:
        plan.close()


# --------------------------------------------------------------------------- one step
def execute_step(bench: Bench, step: Acquire, index: int) -> StepRecord:
    """Run `step` on the devices; return its record (metadata as it will read back).

    Each phase is reported (`report_action`): moving, settling, waiting for the collimator,
    exposing N frames."""
    bench.begin_step(index)
    t_start_s = float(bench.now())
    settle_s = step.settle_s
    if step.pose:
        report_action("moving")
        bench.stage.move_absolute(step.pose)
        bench.stage.wait_on_target(bench.move_timeout_s)
        settle_s += bench.settle_s
    if settle_s > 0:
        report_action("settling")
        bench.sleep(settle_s)
    collimator = bench.collimator
    if step.intensity is not None:
        collimator.set_intensity(step.intensity)
    if step.shutter_open:
        collimator.open_shutter()
        report_action("waiting for the collimator")
        collimator.wait_ready(bench.ready_timeout_s)
    else:
        collimator.close_shutter()
    camera = bench.camera
    camera.set_roi(step.roi)
    if step.exposure_ms is not None:
        camera.set_exposure_ms(step.exposure_ms)
    report_action(f"exposing {step.frames} frame{'s' if step.frames != 1 else ''}")
    stack = camera.grab(step.frames)
    frames = np.asarray(stack.frames)
    if frames.dtype != np.uint16 or frames.ndim != 3 or frames.shape[0] != step.frames:
        raise ProtocolError(
            "camera",
            f"grab({step.frames}) returned {frames.dtype} {frames.shape}, expected uint16 "
            f"[{step.frames}, rows, cols]; check the camera driver",
        )
    record = StepRecord(
        index=index,
        label=step.label,
        meta=dict(step.meta),
        pose_commanded=step.pose,
        pose_readback=bench.stage.position(),
        frames=frames,
        timestamps_s=np.asarray(stack.timestamps_s, dtype=np.float64),
        roi=stack.roi,
        collimator=asdict(collimator.status()),
        exposure_ms=float(camera.exposure_ms()),
        t_start_s=t_start_s,
        t_end_s=float(bench.now()),
        request=step.to_json(),
        camera_meta=dict(stack.metadata),
    )
    return record.normalised()


# --------------------------------------------------------------------------- run
def config_sha256(config_text: str) -> str:
    return hashlib.sha256(config_text.encode("utf-8")).hexdigest()


def build_header(
    procedure: Procedure,
    bench_description: Mapping[str, Any],
    run_id: str,
    config_text: str | None,
    extra: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """The run header (the only builder: recorded and imported runs alike).

    Identity, procedure and params (with units), config hash, versions, the bench's
    `describe()` and the creation time; `extra` adds the caller's keys (operator, ...).
    """
    clash = sorted(set(extra or {}) & set(_RESERVED_HEADER_KEYS))
    if clash:
        raise ValueError(f"header keys {clash} are written by the engine; do not pass them")
    cls = type(procedure)
    header: dict[str, Any] = {
        "run_id": run_id,
        "operator": "",
        **(extra or {}),
        "procedure": {
            "name": procedure.name,
            "title": procedure.title,
            "class": f"{cls.__module__}.{cls.__qualname__}",
        },
        "params": procedure.param_values(),
        "config_sha256": config_sha256(config_text) if config_text is not None else None,
        "software": software_versions(),
        "bench": dict(bench_description),
        "created_utc": utc_now_iso(),
    }
    return header


def _open_for_resume(procedure: Procedure, run_dir: Path, config_text: str | None) -> Run:
    run = Run.open(run_dir)
    state = run.state()
    status = state.status
    if status == "success":
        raise RunFileError(f"{run_dir} finished with success; nothing to resume (start a new run)")
    if status == "running":
        raise RunFileError(
            f"{run_dir} is being written by a live process (pid "
            f"{(state.start or {}).get('pid')}); stop it before resuming"
        )
    if run.procedure_name != procedure.name:
        raise RunFileError(
            f"{run_dir} is a run of {run.procedure_name!r}, not {procedure.name!r}; "
            "resume it with its own procedure"
        )
    wanted = procedure.param_values()
    try:  # a run written before the parameter names changed: read through the mapping
        stored = type(procedure).from_param_values(run.params).param_values()
    except ConfigError as error:
        raise RunFileError(
            f"{run_dir} was run with params {run.params} that {procedure.name} refuses now "
            f"({'; '.join(error.problems)}); start a new run"
        ) from None
    if json_normalise(stored) != json_normalise(wanted):
        raise RunFileError(
            f"{run_dir} was run with params {stored}, not {wanted}; resume with the stored "
            "params or start a new run"
        )
    stored_hash = run.header.get("config_sha256")
    if config_text is not None and stored_hash and stored_hash != config_sha256(config_text):
        raise RunFileError(
            f"{run_dir} was run with another config (sha256 {stored_hash[:12]}...); resume "
            "with its config.toml or start a new run"
        )
    return run


def run_procedure(
    procedure: Procedure,
    bench: Bench,
    run_dir: str | Path,
    *,
    resume: bool = False,
    dry_run: bool = False,
    progress: Progress | None = None,
    header: Mapping[str, Any] | None = None,
    config_text: str | None = None,
) -> RunOutcome:
    """Run (or resume, or dry-run) `procedure` on `bench`, storing into `run_dir`.

    `header` adds keys to run.json (e.g. ``operator``, ``config_path``); `config_text` is
    written to config.toml and hashed. A dry run touches neither devices nor disk and returns
    ``RunOutcome(status="dry-run", dry_run=DryRunReport)``. Pose problems found by walking the
    plan refuse a live run before anything moves (`ConfigError`). Resume refusals and an
    existing run at `run_dir` raise `RunFileError`.
    """
    run_dir = Path(run_dir)
    progress = progress or QuietProgress()
    report = plan_report(procedure, bench)
    if dry_run:
        return RunOutcome("dry-run", run_dir, report.n_steps, report.summary(), dry_run=report)
    if report.problems:
        raise ConfigError(
            report.problems,
            source=f"procedure {procedure.name} (plan walk)",
            hint="Nothing moved. Change the procedure parameters or [stage.limits] in the config.",
        )
    if resume:
        run = _open_for_resume(procedure, run_dir, config_text)
    else:
        run_header = build_header(procedure, bench.describe(), run_dir.name, config_text, header)
        run = Run.create(run_dir, run_header, config_text or "")
    with run.writer_lock():
        if resume:
            run.discard_incomplete()
        return _Execution(procedure, bench, run, progress, report, resume).execute()


class _Execution:
    """One engine pass over a run directory."""

    def __init__(
        self,
        procedure: Procedure,
        bench: Bench,
        run: Run,
        progress: Progress,
        report: DryRunReport,
        resume: bool,
    ) -> None:
        self.procedure = procedure
        self.bench = bench
        self.run_dir = run.path
        self.run = run
        self.progress = progress
        self.report = report
        self.resume = resume
        self.n_stored = run.n_steps if resume else 0
        self.guard = _AbortGuard()
        self._index = 0

    def execute(self) -> RunOutcome:
        status, message, device, analysis_error = "failed", "", None, None
        log = self.run.open_event_log()
        bench_t0_s, wall_t0_s = float(self.bench.now()), time.monotonic()
        try:
            with self.guard:
                log.append(
                    "start",
                    **process_identity(),
                    resume=self.resume,
                    first_step=self.n_stored + 1,
                    bench=self.bench.describe(),
                    planned_steps=self.report.n_steps,
                    estimated_s=self.report.estimated_s,
                )
                status, message, device = self._acquire(log)
                if status == "success":
                    status, message, analysis_error = self._analyze(log, message)
                log.append(
                    "stop",
                    status=status,
                    message=message,
                    device=device,
                    bench_elapsed_s=float(self.bench.now()) - bench_t0_s,
                    wall_elapsed_s=time.monotonic() - wall_t0_s,
                )
        finally:
            self.guard.disarm()
            log.close()
            self.progress.finish(status, message)
        return RunOutcome(status, self.run_dir, self.run.n_steps, message, device, analysis_error)

    def _acquire(self, log: EventLog) -> tuple[str, str, str | None]:
        """Walk the plan; always leaves the bench safe. Returns (status, message, device)."""
        status, message, device = "failed", "", None
        try:
            try:
                self.guard.arm()
                self.bench.attach_logs(self.run.devices_dir)
                title = self.procedure.title or self.procedure.name
                self.progress.start(title, self.report.n_steps, self.report.estimated_s)
                if self.n_stored:
                    self.progress.message(f"resuming after step {self.n_stored}")
                with reporting_actions(self.progress.action):
                    for _ in _walk(self.procedure, self.bench, self._produce(log)):
                        pass
                if self._index < self.n_stored:
                    raise RunFileError(
                        f"{self.run_dir} holds {self.n_stored} steps but the plan has only "
                        f"{self._index}; the plan changed since the run was recorded"
                    )
            finally:
                self.guard.disarm()
            status, message = "success", f"{self._index} steps done"
        except (ProcedureAborted, KeyboardInterrupt) as exc:
            status = "aborted"
            message = f"{exc or 'interrupted'}; {self.run.n_steps} steps on disk, resume to go on"
        except DeviceError as exc:
            device, message = exc.device, str(exc)
            log.append("error", device=exc.device, message=message, traceback=_tb(exc))
        except Exception as exc:
            message = f"{type(exc).__name__}: {exc}"
            log.append("error", device=None, message=message, traceback=_tb(exc))
        finally:
            self._safe_state(log)
        return status, message, device

    def _produce(self, log: EventLog):
        def produce(index: int, step: Acquire) -> StepRecord:
            self._index = index
            estimated_s = float(self.bench.estimate_step_s(step))
            if index <= self.n_stored:
                record = self.run.step(index)
                if json_normalise(record.request) != step.to_json():
                    raise RunFileError(
                        f"{self.run_dir}: stored step {index} was {record.request}, the plan now "
                        f"asks {step.to_json()}; the plan is not deterministic or changed"
                    )
                self.progress.step_done(index, estimated_s, "", replayed=True)
                return record
            problems = self.bench.check_pose(step.pose) if step.pose else []
            if problems:
                raise ProcedureAborted(
                    f"step {index} ({step.label}) refused before moving: {'; '.join(problems)}"
                )
            with self.guard.critical():
                log.append(
                    "step", index=index, label=step.label, pose=step.pose, frames=step.frames
                )
            self.progress.step_started(index, step.label, estimated_s)
            record = execute_step(self.bench, step, index)
            with self.guard.critical():
                path = self.run.write_step(record)
                log.append("checkpoint", index=index, file=f"steps/{path.name}")
            self.progress.step_done(
                index, estimated_s, self.procedure.live_summary(record), replayed=False
            )
            return record

        return produce

    def _safe_state(self, log: EventLog) -> None:
        try:
            self.bench.safe_state()
        except Exception as exc:  # the bench promises not to raise; record if it does
            log.append("safe_state", ok=False, message=f"{type(exc).__name__}: {exc}")
            return
        log.append("safe_state", ok=True)

    def _analyze(self, log: EventLog, message: str) -> tuple[str, str, str | None]:
        try:
            try:
                self.guard.arm()
                self.progress.action("analysing")
                with reporting_actions(lambda text: self.progress.action(f"analysing: {text}")):
                    error = analyze_into(self.run, self.procedure, log, reraise=False)
            finally:
                self.guard.disarm()
        except ProcedureAborted as exc:
            return (
                "aborted",
                f"{exc} before the analysis finished; all steps are on disk, run "
                "`station analyze` or resume",
                None,
            )
        if error:
            return "success", f"{message}; analysis failed: {error}", error
        return "success", f"{message}; analysis written", None


def _tb(exc: BaseException) -> str:
    return "".join(traceback.format_exception(exc))


# --------------------------------------------------------------------------- analysis
def analyze_into(run: Run, procedure: Procedure, log: EventLog, *, reraise: bool) -> str | None:
    """Run `procedure.analyze(run)` into results.json; on failure store an error section.

    The raw data stay untouched. Returns None on success, else the error text (or re-raises
    the analysis error when `reraise`).
    """
    try:
        section = procedure.analyze(run)
        run.write_results(procedure.name, section)
    except ProcedureAborted:
        raise
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}"
        trace = _tb(exc)
        run.write_results(
            procedure.name,
            {"error": {"type": type(exc).__name__, "message": str(exc), "traceback": trace}},
        )
        log.append("analysis", ok=False, message=error, traceback=trace)
        if reraise:
            raise
        return error
    log.append("analysis", ok=True, keys=sorted(section))
    return None


def analyze_run(run_dir: str | Path, procedure: Procedure | type[Procedure]) -> dict[str, Any]:
    """Rerun the analysis of a stored run (``station analyze``); returns the results section.

    A class is instantiated from the run's stored params. Raises `RunFileError` for another
    procedure's run or a live run. A failing analysis is recorded (an ``analysis`` event with
    ``ok: false`` that supersedes the stop record's analysis state, and an error section in
    results.json); a station error is re-raised as is, any other exception as `AnalysisError`
    naming the run (its traceback is in events.jsonl and results.json).
    """
    run = Run.open(run_dir)
    if isinstance(procedure, type):
        procedure = procedure.from_param_values(run.params)
    if run.procedure_name != procedure.name:
        raise RunFileError(f"{run.path} is a run of {run.procedure_name!r}, not {procedure.name!r}")
    if run.status() == "running":
        raise RunFileError(f"{run.path} is still being written; analyse it when it has stopped")
    with run.open_event_log() as log:
        try:
            analyze_into(run, procedure, log, reraise=True)
        except StationError:
            raise
        except Exception as exc:
            raise AnalysisError(
                f"analysis of {run.path} failed: {type(exc).__name__}: {exc} (traceback in "
                f"{run.events_path.name} and results.json; the raw data are untouched)"
            ) from exc
    return run.read_results()[procedure.name]
