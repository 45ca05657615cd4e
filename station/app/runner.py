"""Running procedures on a bench from a config: the glue behind `station run`/`analyze`/`demo`.

One run is a directory made by the engine (docs/run-format.md). A `full` run is a parent
directory holding one sub-run per procedure the mount supports, in order, with one report.
The report is written at the end of every run; a failing report never loses the run.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from procedures.base import Procedure
from procedures.engine import analyze_run, run_procedure
from procedures.loader import load_procedure_file
from procedures.progress import make_progress
from procedures.registry import FULL_RUN_ORDER, PROCEDURES, with_built_in
from station import integrity
from station.app.bench import open_bench
from station.config import BenchConfig
from station.errors import ConfigError, RunFileError, StationError
from station.files import atomic_write_text, dumps
from station.runfile import Run, create_index, new_run_id, run_path

log = logging.getLogger(__name__)


def procedure_class(name_or_file: str) -> type[Procedure]:
    """A built-in procedure by name, or the one defined in an operator's FILE.py."""
    if name_or_file.endswith(".py"):
        return load_procedure_file(name_or_file)
    if name_or_file not in PROCEDURES:
        raise ConfigError(
            [
                f"procedure {name_or_file!r}: unknown; choose one of {sorted(PROCEDURES)}, "
                "full, or an operator's procedure FILE.py"
            ],
            "command line",
        )
    return PROCEDURES[name_or_file]


def check_params(procedure: Procedure, check_files: bool = True) -> None:
    """Refuse, before the bench opens, values that would only fail in the analysis.

    The values themselves were checked when the procedure was made (each `Param`'s limits,
    choices and `check`); with `check_files`, the files they name are checked too
    (`Procedure.preflight`, e.g. that a reference run holds a reference ePSF). Raises
    `ConfigError`.
    """
    problems = procedure.preflight() if check_files else []
    if problems:
        raise ConfigError(problems, f"procedure {procedure.name} parameters")


def calibration_reader():
    """The reader of calibration.json (`station.compare.CalibrationReader`) of the built-in
    procedure that writes it (the one declaring `calibration_figures`)."""
    return next(
        cls.calibration_figures
        for cls in PROCEDURES.values()
        if getattr(cls, "calibration_figures", None) is not None
    )


def check_mount(cls: type[Procedure], mount: str) -> None:
    """Refuse, before the bench opens, a procedure whose declared `mounts` exclude `mount`."""
    mounts = getattr(cls, "mounts", None)
    if mounts and mount not in mounts:
        raise ConfigError(
            [f"bench.mount: the {cls.name} procedure needs the {' or '.join(mounts)} mount, "
             f"got {mount!r}"],
            f"procedure {cls.name}",
            hint=f"Set bench.mount to one of {', '.join(map(repr, mounts))} and mount the "
            "device accordingly (the sensor mount: the whole star sensor on the stage).",
        )  # fmt: skip


def config_header(config: BenchConfig, truth: dict[str, Any] | None = None) -> dict[str, Any]:
    """The header keys a run takes from its config (and the simulator's truth, if any)."""
    header = {
        "operator": config.station.operator,
        "sensor_serial": config.sensor.serial_number,
        "bench_name": config.station.name,
        "config_hash": config.hash(),
        "mount": config.bench.mount,
    }
    if truth is not None:
        header["truth"] = truth
    return header


def run_single(
    procedure: str | type[Procedure],
    config: BenchConfig,
    out_dir: Path,
    values: dict[str, Any] | None = None,
    *,
    name: str | None = None,
    resume_dir: Path | None = None,
    progress_mode: str = "auto",
    report: bool = True,
    dry_run: bool = False,
    check_files: bool = True,
) -> Path | None:
    """Run one procedure; returns its run directory (None for a dry run).

    Parameters are checked before the bench opens (`check_params`). A dry run prints the plan
    summary and raises `ConfigError` listing the poses outside the limits, if any. A live run
    that ends failed or aborted raises `RunFileError` with the stop message.
    """
    cls = procedure_class(procedure) if isinstance(procedure, str) else procedure
    if resume_dir is not None:
        stored = Run.open(resume_dir)
        proc = cls.from_param_values(stored.params)
        run_dir = Path(resume_dir)
    else:
        proc = cls(**dict(values or {}))
        run_dir = run_path(out_dir, name or new_run_id(cls.name))
    check_params(proc, check_files=check_files)
    check_mount(cls, config.bench.mount)
    config_text = config.to_toml()
    progress = make_progress(progress_mode)
    with open_bench(config, connect=not dry_run) as bench:
        outcome = run_procedure(
            proc,
            bench,
            run_dir,
            resume=resume_dir is not None,
            dry_run=dry_run,
            progress=progress,
            header=None if dry_run or resume_dir else config_header(config, bench.truth()),
            config_text=config_text,
        )
    if not dry_run:  # the device logs are closed now: record what they grew to
        integrity.record_growing(run_dir, integrity.growing_files(run_dir))
    if dry_run:
        print(f"{proc.name}: {outcome.message}")
        if outcome.dry_run.problems:
            raise ConfigError(
                outcome.dry_run.problems, f"procedure {proc.name} (dry run: would be refused)"
            )
        return None
    if report:
        write_report_safely(run_dir, cls)
    if outcome.status != "success":
        raise RunFileError(f"run {run_dir} ended {outcome.status}: {outcome.message}")
    return run_dir


def run_full(
    config: BenchConfig,
    out_dir: Path,
    *,
    name: str | None = None,
    resume_dir: Path | None = None,
    progress_mode: str = "auto",
    report: bool = True,
    dry_run: bool = False,
    overrides: dict[str, dict[str, Any]] | None = None,
) -> Path | None:
    """Every procedure the mount supports, in order, as sub-runs of one parent directory.

    A later procedure's parameter that takes a run of an earlier one (`Param.run_of`, e.g.
    ``reference.run``) is that sub-run, unless given. `overrides` maps
    a procedure name to its parameter values; they are kept in ``full.json``. With
    `resume_dir` (the parent), finished sub-runs are kept, the first unfinished resumed and the
    later ones started with the stored overrides; another config is refused (`RunFileError`).
    A dry run writes nothing.
    """
    order = FULL_RUN_ORDER[config.bench.mount]
    parent = Path(resume_dir) if resume_dir else run_path(out_dir, name or new_run_id("full"))
    if resume_dir is not None:
        overrides = _stored_full_overrides(parent, config, overrides)
    overrides = {key: dict(value) for key, value in (overrides or {}).items()}
    if not dry_run:
        parent.mkdir(parents=True, exist_ok=True)
        create_index(parent)  # full.json and the parent's report are recorded in it
        atomic_write_text(
            parent / "full.json",
            dumps(
                {"procedures": list(order), "config_hash": config.hash(), "overrides": overrides},
                indent=2,
            ),
        )
    started = time.monotonic()
    finished: dict[str, Path] = {}  # procedure name -> its sub-run
    for position, proc_name in enumerate(order, start=1):
        sub_name = f"{position:02d}-{proc_name}"
        sub_dir = parent / sub_name
        values = dict(overrides.get(proc_name, {}))
        for key, param in PROCEDURES[proc_name].params().items():
            if param.run_of in finished:
                values.setdefault(key, str(finished[param.run_of]))
        resume = sub_dir.exists() and (sub_dir / "run.json").exists()
        if resume and Run.open(sub_dir).status() == "success":
            log.info("%s already finished", sub_dir)
        else:
            run_single(
                proc_name,
                config,
                parent,
                values,
                name=sub_name,
                resume_dir=sub_dir if resume else None,
                progress_mode=progress_mode,
                report=False,
                dry_run=dry_run,
                check_files=not dry_run,
            )
        finished[proc_name] = sub_dir
    if dry_run:
        return None
    atomic_write_text(
        parent / "full.json",
        dumps(
            {
                "procedures": list(order),
                "config_hash": config.hash(),
                "overrides": overrides,
                "wall_time_s": time.monotonic() - started,
            },
            indent=2,
        ),
    )
    if report:
        write_report_safely(parent)
    return parent


def _stored_full_overrides(
    parent: Path, config: BenchConfig, overrides: dict[str, dict[str, Any]] | None
) -> dict[str, dict[str, Any]] | None:
    """The overrides a `full` run was started with (full.json); refuses another config."""
    path = parent / "full.json"
    if not path.is_file():
        raise RunFileError(f"{parent} is not a full run (no full.json); check the path")
    stored = json.loads(path.read_text(encoding="utf-8"))
    if stored.get("config_hash") not in (None, config.hash()):
        raise RunFileError(
            f"{parent} was run with another config (hash {stored['config_hash']}); resume with "
            "its own config or start a new run"
        )
    if overrides and overrides != stored.get("overrides", overrides):
        raise RunFileError(f"{parent} was started with parameters {stored.get('overrides')}")
    if overrides:
        return overrides
    known = PROCEDURES  # a run started before the parameter names changed: today's names
    return {
        name: known[name].current_names(values) if name in known else values
        for name, values in (stored.get("overrides") or {}).items()
    }


def write_report_safely(run_dir: Path, procedure: type[Procedure] | None = None):
    """Write the report (built-in procedures and `procedure`, e.g. an operator's own).

    A failure is logged and never loses the run.
    """
    try:
        return write_report_recorded(run_dir, procedure)
    except Exception as error:  # noqa: BLE001 - the run on disk matters more than its report
        log.error(
            "report of %s failed: %s (run `station report %s` again)", run_dir, error, run_dir
        )
        return None


def write_report_recorded(
    run_dir: Path, procedure: type[Procedure] | None = None, *, renders: bool = True
):
    """Write the report of `run_dir` and record its files in the run's checksum index (the
    report writer does not go through `station.files`)."""
    from station.report import write_report

    started = time.time()
    extra = [procedure] if procedure else []
    paths = write_report(run_dir, procedures=with_built_in(*extra), renders=renders)
    integrity.sync_written(Path(run_dir), "report", started)
    return paths


def reanalyze(
    run_dir: Path,
    overrides: dict[str, Any] | None = None,
    report: bool = True,
    procedure_file: str | None = None,
) -> dict[str, Any]:
    """Recompute a run's results from its raw data alone (no devices).

    `overrides` sets analysis parameters (`Param.stage` ``analysis``; a plan parameter is
    refused: it needs a new run); the results section records them under
    ``analysis_overrides`` (``{name: {"value": new, "run_value": stored}}``). A run of an
    operator's own procedure needs its file again (`procedure_file`): a run directory is data
    and never names code to run. The results it replaces are kept as ``results/previous/NNN/``;
    a failure leaves them in place and is recorded as ``results/failed-<utc>.json``
    (`Run.results_update`), then raised.
    """
    run = Run.open(run_dir)
    cls = procedure_class(procedure_file or run.procedure_name)
    if cls.name != run.procedure_name:
        raise ConfigError(
            [
                f"--procedure: {procedure_file} defines {cls.name!r}, the run is of "
                f"{run.procedure_name!r}"
            ],
            "cli",
        )
    stored = cls.from_param_values(run.params)
    procedure, given = _with_analysis_overrides(stored, dict(overrides or {}))
    check_params(procedure)
    logged = _analysis_events(run)
    try:
        with run.results_update(cls.name):
            run.config_text()  # fail fast on what every analysis reads: config, log, results
            run.events()
            if run.results_path.exists():  # one that is gone is recomputed
                run.read_results()
            section = analyze_run(run_dir, procedure)
            if given:
                section = {**section, "analysis_overrides": given}
                run.write_results(cls.name, section)
    except StationError as error:
        # the engine logged the failure (an `analysis` event with its traceback): say so
        error.logged = _analysis_events(run) > logged
        raise
    if report:
        write_report_safely(Path(run_dir), cls)
    return section


def _with_analysis_overrides(
    stored: Procedure, overrides: dict[str, Any]
) -> tuple[Procedure, dict[str, dict[str, Any]]]:
    """The run's procedure with `overrides` applied, and what they set
    (``{name: {"value": new, "run_value": stored}}``).

    Raises `ConfigError` for a plan parameter (it changes what is acquired: a new run) and for
    a name or value the procedure refuses (old names with their new key)."""
    cls = type(stored)
    params = cls.params()
    plan = [
        f"{key}: a plan parameter of {cls.name} (it changes what is acquired); start a new run "
        f"with -p {key}=VALUE, or override an analysis parameter "
        f"({', '.join(k for k, p in params.items() if p.stage == 'analysis') or 'none'})"
        for key in overrides
        if key in params and params[key].stage != "analysis"
    ]
    if plan:
        raise ConfigError(plan, f"station analyze: {cls.name} parameters")
    procedure = cls(**{**stored.values(), **overrides})
    before, after = stored.param_values(), procedure.param_values()
    given = {
        key: {"value": after[key]["value"], "run_value": before[key]["value"]}
        for key in overrides
        if key in after
    }
    return procedure, given


def _analysis_events(run: Run) -> int:
    """Number of ``analysis`` events in the run's log (0 if it cannot be read)."""
    try:
        return sum(1 for event in run.events() if event.get("event") == "analysis")
    except RunFileError:
        return 0


# The demo's S-curve: the default phase scan reduced to 2 x 2 pixels a phase and 5 frames a visit
# (100 nodes x 4 visits; 20 frames a node, as the grid scan's 20 a position; the stage's error
# averaged by sqrt(4)): its sub-run took 7.5 s against the grid scan's 11 s; the full default
# (1600 visits x 20 frames, 66 s as a run of its own) would make the demo about twice as slow.
