"""The `station` command line.

Every command turns the station's typed errors into one clear message and a non-zero
exit status; tracebacks are only for bugs. Commands:

  station config check FILE                  validate a config, print it resolved
  station check --config FILE                connect to every device, print a status table
  station sim serve --config FILE            run the stage and collimator emulators
  station sim render --config FILE --x --y   write one simulated frame
  station sim sky --config FILE --images N --out DIR   simulated night-sky frames
  station procedures                         list procedures and their parameters
  station run PROC|FILE.py --config --out    run a procedure (also --resume, --dry-run)
  station runs DIR [--verify]                list runs with their status (and their checksums)
  station verify RUN|FILE...                 check a run's files (or an export) against its hashes
  station analyze RUN                        recompute results from a run's raw data
  station import --frames --poses --config --out --procedure   recorded frames -> a run
  station import --hdf5 FILE --out RUN       a run exported as HDF5 -> its run directory
  station import --fits-run FILE --out RUN   a one-file FITS run -> its run dir, re-analysed
  station export RUN --format hdf5|fits-run|frames [--out]   a run -> one file (or frames)
  station report RUN                         write the report of a run
  station sky FRAMES --calibration RUN --out OUT   the calibration checked on sky frames
  station demo --out DIR [--quick]           the main job on both simulated benches
"""

from __future__ import annotations

import logging
import signal
import sys
import time
from pathlib import Path

import click
import numpy as np

from station.app.bench_config import load_bench_config
from station.config import BenchConfig, load_config_text
from station.errors import ConfigError, StationError

log = logging.getLogger("station")

PATH = click.Path(path_type=Path)  # every file or folder named on the command line is a `Path`


def _path_option(*names: str, **options):
    """A click option whose value is a `Path` (`options` as for `click.option`)."""
    return click.option(*names, type=PATH, **options)


# the operator's procedure file that a run of an own procedure is read with (`analyze`, `report`)
_procedure_file_option = click.option(
    "--procedure",
    "procedure_file",
    default=None,
    help="the operator's FILE.py of a run of an own procedure",
)

# how a run shows its progress on the terminal (`station run`, `station demo`)
_progress_option = click.option(
    "--progress",
    "progress_mode",
    default="auto",
    type=click.Choice(["auto", "rich", "plain", "quiet"]),
)


class StationGroup(click.Group):
    """Click group that prints `StationError`s as messages, not tracebacks.

    The traceback of an error about a run's files goes to that run's events.jsonl (an
    ``error`` event), never to the terminal.
    """

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except StationError as error:
            _log_traceback(error, ctx.invoked_subcommand or "")
            click.secho(f"error: {error}", fg="red", err=True)
            sys.exit(2 if isinstance(error, ConfigError) else 1)


def _log_traceback(error: StationError, command: str) -> None:
    """Append an ``error`` event with the traceback to the run a `RunFileDamaged` names.

    Only appended to a log that exists (a deleted log is not recreated); nothing is written
    when the run folder is not a run.
    """
    import traceback

    from station.files import INDEX_FILE
    from station.runfile import EVENTS_FILE, HEADER_FILE, EventLog

    run_dir = getattr(error, "run", None)
    if run_dir is None or getattr(error, "logged", False):  # logged: the engine wrote it
        return
    run_dir = Path(run_dir)
    events = run_dir / EVENTS_FILE
    is_run = (run_dir / HEADER_FILE).exists() or (run_dir / INDEX_FILE).is_file()
    if not run_dir.is_dir() or not events.is_file() or not is_run:
        return
    try:
        with EventLog(events) as events_log:
            events_log.append(
                "error",
                device=None,
                command=f"station {command}",
                message=str(error),
                traceback="".join(traceback.format_exception(error)),
            )
    except OSError as exc:  # the message on the terminal matters more
        log.warning("could not record the error in %s: %s", events, exc)


@click.group(cls=StationGroup)
@click.version_option(package_name="star-calibration-station")
def main() -> None:
    """Star-sensor ground-calibration station."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


# ---------------------------------------------------------------- config


@main.group("config")
def config_group() -> None:
    """Bench config files."""


@config_group.command("check")
@click.argument("config_file", type=PATH)
@_path_option(
    "--procedure",
    "procedure_files",
    multiple=True,
    help="an operator's procedure FILE.py whose declared limits [acceptance] may name",
)
def config_check(config_file: Path, procedure_files: tuple[Path, ...]) -> None:
    """Validate CONFIG_FILE and print the resolved config (defaults filled in).

    Its ``[acceptance]`` may name the limits the built-in procedures declare, and those of each
    operator procedure file given with ``--procedure``.
    """
    not_files = [str(p) for p in procedure_files if p.suffix != ".py"]
    if not_files:
        raise ConfigError(
            [f"--procedure {name}: give an operator's procedure FILE.py" for name in not_files],
            "command line",
        )
    config = load_bench_config(config_file, *procedure_files)
    click.echo(f"# {config_file}: valid, config hash {config.hash()}")
    click.echo(config.to_toml())


# ---------------------------------------------------------------- devices


@main.command("check")
@_path_option("--config", "config_file", required=True)
def check(config_file: Path) -> None:
    """Connect to every device and print identity, status and position."""
    from rich.console import Console
    from rich.table import Table

    from station.app.bench import open_bench

    config = load_bench_config(config_file)
    with open_bench(config, prepare=False) as bench:
        table = Table(title=f"bench {config.station.name} ({config.bench.mount} mount)")
        table.add_column("device")
        table.add_column("identity")
        table.add_column("state")
        position = bench.stage.position()
        table.add_row(
            "stage",
            bench.stage.identify(),
            ", ".join(f"{a}={v:.5f}" for a, v in position.items())
            + f"; referenced={bench.stage.is_referenced()}",
        )
        status = bench.collimator.status()
        table.add_row(
            "collimator",
            bench.collimator.identify(),
            f"ready={status.ready} warming_up={status.warming_up} lamp_fault={status.lamp_fault} "
            f"over_temp={status.over_temperature} shutter_open={status.shutter_open} "
            f"intensity={status.intensity:.3f} {status.temperature_c:.1f} degC "
            f"{status.lamp_hours:.1f} h",
        )
        roi = bench.camera.roi()
        temperature = getattr(bench.camera, "temperature_c", lambda: None)()
        table.add_row(
            "camera",
            bench.camera.identify(),
            f"{bench.camera.width_px}x{bench.camera.height_px} px, {bench.camera.bit_depth} bit, "
            f"exposure {bench.camera.exposure_ms():.3g} ms, roi {roi.width}x{roi.height}"
            + ("" if temperature is None else f", {temperature:.1f} degC"),
        )
        Console().print(table)
    click.echo("all devices answered; stage halted and shutter closed")


@main.group("sim")
def sim_group() -> None:
    """The simulated bench."""


@sim_group.command("serve")
@_path_option("--config", "config_file", required=True)
@click.option("--duration-s", type=float, default=None, help="stop after this many seconds")
def sim_serve(config_file: Path, duration_s: float | None) -> None:
    """Run the stage and collimator emulators until Ctrl-C, for any external client."""
    from sim_backend.world import SimWorld

    config = _simulated(load_bench_config(config_file))
    world = SimWorld(config)
    stage_path, modbus_port = world.start()
    stage_tcp = world.stage.serve_tcp(0)
    click.echo(f"stage (PI GCS 2.0) on pseudo-terminal {stage_path}")
    click.echo(f"stage (PI GCS 2.0) on TCP 127.0.0.1:{stage_tcp}")
    click.echo(f"collimator (Modbus TCP) on 127.0.0.1:{modbus_port}, unit id 1")
    click.echo("Ctrl-C to stop")
    stop = {"now": False}

    def _stop(*_):
        stop["now"] = True

    previous = signal.signal(signal.SIGTERM, _stop)
    deadline = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop["now"] and (deadline is None or time.monotonic() < deadline):
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        world.stop()
        click.echo("emulators stopped")


@sim_group.command("render")
@_path_option("--config", "config_file", required=True)
@click.option("--x", "x_px", required=True, type=float, help="star x on the sensor, px")
@click.option("--y", "y_px", required=True, type=float, help="star y on the sensor, px")
@_path_option(
    "--out",
    "out_file",
    required=True,
    help="output image (.png or .tif, 16 bit); a .npy is written beside it",
)
@click.option("--window-px", type=int, default=64, help="window size for large sensors")
@click.option("--frame", type=int, default=0, help="frame number (noise key)")
@click.option("--defocus-mm", type=float, default=0.0, help="stage Z of a detector-mount bench, mm")
def sim_render(
    config_file: Path,
    x_px: float,
    y_px: float,
    out_file: Path,
    window_px: int,
    frame: int,
    defocus_mm: float,
) -> None:
    """Write one simulated frame with the star at (X, Y).

    The frame is the simulated camera's (`SimCamera.expose`): field aberrations at the star's
    field position and the defocus apply, shutter open at the config's collimator intensity,
    noise keyed by (seed, step 0, FRAME).
    """
    import cv2

    from sim_backend.camera import SimCamera
    from sim_backend.world import SimWorld
    from station.devices import Roi

    if out_file.suffix.lower() not in (".png", ".tif", ".tiff"):
        raise ConfigError([f"--out: use a .png or .tif file name, got {out_file.name}"], "cli")
    config = _simulated(load_bench_config(config_file))
    world = SimWorld(config)
    sensor = config.sensor
    if sensor.width_px * sensor.height_px <= 1024 * 1024:
        roi = Roi(0, 0, sensor.width_px, sensor.height_px)
    else:
        half = window_px // 2
        col0 = int(np.clip(round(x_px) - half, 0, sensor.width_px - window_px))
        row0 = int(np.clip(round(y_px) - half, 0, sensor.height_px - window_px))
        roi = Roi(col0, row0, window_px, window_px)
    camera = SimCamera(world, config.camera.exposure_ms, config.camera.gain)
    camera.set_roi(roi)
    spot = world.spot_at_pixel(x_px, y_px, defocus_mm)
    image = camera.expose(spot, config.collimator.intensity, step=0, frame=frame)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_file), image)
    np.save(out_file.with_suffix(".npy"), image)
    click.echo(
        f"wrote {out_file} and {out_file.with_suffix('.npy')}: {roi.width}x{roi.height} px at "
        f"({roi.col0}, {roi.row0}), peak {int(image.max())} ADU"
    )


@sim_group.command("sky")
@_path_option("--config", "config_file", required=True)
@click.option("--images", "n_images", required=True, type=int, help="number of sky frames")
@_path_option("--out", "out_dir", required=True, help="new folder")
@click.option("--mag", type=float, default=None, help="magnitude limit, Gaia G ([sim.sky])")
@click.option("--seed", type=int, default=None, help="seed of attitudes and noise ([sim] seed)")
@click.option("--exposure-ms", type=float, default=None, help="exposure, ms ([sim.sky])")
def sim_sky(
    config_file: Path,
    n_images: int,
    out_dir: Path,
    mag: float | None,
    seed: int | None,
    exposure_ms: float | None,
) -> None:
    """Write night-sky frames of real catalog fields at random attitudes, as the simulated
    sensor-mount bench sees them, with dark frames, frames.csv and truth.json (docs/config.md,
    "Sky frames")."""
    from station.app.sky_frames import write_sky_frames

    config = load_bench_config(config_file)

    def _frame_done(frame, name: str) -> None:
        if frame.role == "sky":
            click.echo(f"  {name}  {frame.stars.on_sensor.sum():4d} stars on the array")

    outcome = write_sky_frames(
        config,
        n_images,
        out_dir,
        mag=mag,
        seed=seed,
        exposure_ms=exposure_ms,
        config_file=str(config_file),
        on_frame=_frame_done,
    )
    click.echo(
        f"wrote {outcome.n_sky} sky and {outcome.n_dark} dark frames to {outcome.out_dir} "
        f"({outcome.seconds_per_frame:.2f} s per sky frame; median "
        f"{outcome.median_stars_within_limit:g} stars within the limit per frame)"
    )


def _simulated(config: BenchConfig) -> BenchConfig:
    if config.sim is None:
        raise ConfigError(["sim: this command needs a simulated bench ([sim] section)"], "cli")
    return config


# ---------------------------------------------------------------- procedures


@main.command("procedures")
def procedures_list() -> None:
    """List the built-in procedures and their parameters (set them with -p KEY=VALUE)."""
    from procedures.registry import PROCEDURES

    for name, cls in PROCEDURES.items():
        click.secho(f"{name}: {cls.title}", bold=True)
        for key, param in cls.params().items():
            limits = ""
            if param.minimum is not None or param.maximum is not None:
                limits = f" [{param.minimum}, {param.maximum}]"
            unit = f" {param.unit}" if param.unit else ""
            default = param.stored(param.default)
            stage = " (analysis)" if param.stage == "analysis" else ""
            click.echo(f"  {key} = {default!r}{unit}{limits}{stage}  {param.help}")
    click.echo(
        "(analysis): `station analyze RUN -p KEY=VALUE` may change it; the others need a new run"
    )
    click.echo("full: every procedure the configured mount supports, in order, one report")


def _parse_params(pairs: tuple[str, ...]) -> dict[str, str]:
    values = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError([f"-p {pair!r}: write parameters as KEY=VALUE"], "command line")
        values[key.strip().replace("-", "_")] = value
    return values


def _directory_options(kind: str, default_out: Path, resume_help: str):
    """The --out, --name and --resume options of a command that makes a `kind` directory."""

    def decorate(command):
        for option in reversed(
            (
                _path_option(
                    "--out",
                    "out_dir",
                    default=default_out,
                    show_default=True,
                    help=f"folder the {kind} directory is made in",
                ),
                click.option(
                    "--name",
                    default=None,
                    help=f"{kind} directory name (default: time + procedure)",
                ),
                _path_option("--resume", "resume_dir", default=None, help=resume_help),
            )
        ):
            command = option(command)
        return command

    return decorate


@main.command("run")
@click.argument("procedure")
@_path_option("--config", "config_file", help="bench config (not needed with --resume)")
@_directory_options("run", Path("runs"), "continue this run after its last checkpoint")
@click.option("--dry-run", is_flag=True, help="check the plan (limits, frames, duration) only")
@click.option("--reference", default=None, help="reference-psf run to use (-p reference.run=RUN)")
@click.option("-p", "--param", "params", multiple=True, help="procedure parameter KEY=VALUE")
@_progress_option
@click.option("--no-report", is_flag=True, help="do not write the report at the end")
def run(
    procedure: str,
    config_file: Path | None,
    out_dir: Path,
    name: str | None,
    resume_dir: Path | None,
    dry_run: bool,
    reference: str | None,
    params: tuple[str, ...],
    progress_mode: str,
    no_report: bool,
) -> None:
    """Run PROCEDURE (a built-in name, `full`, or an operator's FILE.py) on the bench."""
    from station.app.runner import run_full, run_single

    values = _parse_params(params)
    if reference:
        values["reference.run"] = reference
    if resume_dir is not None and values:
        raise ConfigError(
            [
                "-p/--reference: a resumed run keeps its stored parameters; drop them or "
                "start a new run"
            ],
            "command line",
        )
    if config_file is not None:
        # with --resume the engine refuses another config
        config = load_bench_config(config_file, procedure)
    elif resume_dir is not None:
        config = _stored_config(resume_dir)
    else:
        raise ConfigError(["--config: give the bench config file (or --resume RUN)"], "cli")
    options = dict(progress_mode=progress_mode, report=not no_report, dry_run=dry_run)
    if procedure == "full":
        overrides = _full_overrides(config, values)
        outcome_dir = run_full(
            config, out_dir, name=name, resume_dir=resume_dir, overrides=overrides, **options
        )
    else:
        outcome_dir = run_single(
            procedure, config, out_dir, values, name=name, resume_dir=resume_dir, **options
        )
    if outcome_dir is not None:
        click.echo(f"run directory: {outcome_dir}")


def _stored_config(resume_dir: Path) -> BenchConfig:
    """The config a run was made with: RUN/config.toml, or a `full` run's first sub-run's."""
    from station.errors import RunFileError

    candidates = [Path(resume_dir) / "config.toml", *sorted(Path(resume_dir).glob("*/config.toml"))]
    for path in candidates:
        if path.is_file():
            return load_config_text(path.read_text(encoding="utf-8"), str(path))
    raise RunFileError(
        f"{resume_dir}: no config.toml found (is it a run directory written by `station run`?); "
        "check the path or give --config"
    )


def _full_overrides(config: BenchConfig, values: dict[str, str]) -> dict[str, dict[str, str]]:
    """`-p` of a `full` run: `PROC.KEY=V` sets one procedure, `KEY=V` each one that has KEY
    (KEY may be a group's, ``reference.frames_per_position``); an old name is refused with its
    new one."""
    from procedures.registry import FULL_RUN_ORDER, PROCEDURES

    order = FULL_RUN_ORDER[config.bench.mount]
    overrides: dict[str, dict[str, str]] = {}
    linked: list[tuple[str, str, str]] = []  # (procedure, parameter, value)
    problems = []
    for key, value in values.items():
        proc_name, param = _full_target(key)
        targets = [proc_name] if proc_name else [n for n in order if key in PROCEDURES[n].params()]
        renamed = {PROCEDURES[n].current_names({param: None}).popitem()[0] for n in order}
        if proc_name not in (None, *order):
            problems.append(f"{key}: full runs {', '.join(order)} on this mount")
        elif not targets and renamed - {param}:
            problems.append(f"{key}: renamed to {' / '.join(sorted(renamed - {param}))}")
        elif not targets:
            problems.append(f"{key}: no procedure of this full run has that parameter")
        else:
            for name in targets:
                overrides.setdefault(name, {})[param] = value
            if not proc_name:
                linked += [(name, sub, value) for name, sub in _run_of_targets(key, order)]
    for name, param, value in linked:  # a key given for that procedure itself wins
        overrides.setdefault(name, {}).setdefault(param, value)
    if problems:
        raise ConfigError(problems, "command line")
    return overrides


def _run_of_targets(key: str, order: tuple[str, ...]) -> list[tuple[str, str]]:
    """(procedure, parameter) pairs a group key (``reference.frames_per_position``) also sets
    in a `full` run: the group takes the run of an earlier procedure of the order
    (`Param.run_of`, ``reference.run``), and that procedure has the parameter under its own
    name (reference-psf's ``frames_per_position``)."""
    from procedures.registry import PROCEDURES

    prefix, _, sub = key.partition(".")
    found = []
    for name in order:
        group = {k: p for k, p in PROCEDURES[name].params().items() if k.startswith(prefix + ".")}
        if key not in group:
            continue
        found += [
            (p.run_of, sub)
            for p in group.values()
            if p.run_of in order and sub in PROCEDURES[p.run_of].params()
        ]
    return found


def _full_target(key: str) -> tuple[str | None, str]:
    """(procedure, parameter) of a `full` run's `-p` key: ``scurve.window_px`` names the
    procedure (``reference_psf.window_px`` for reference-psf: the CLI writes ``-`` as ``_``);
    any other key (``window_px``, a group's ``reference.window_px``) names none."""
    from procedures.registry import PROCEDURES

    head, dot, rest = key.partition(".")
    names = {name.replace("-", "_"): name for name in PROCEDURES}
    return (names[head], rest) if dot and head in names else (None, key)


def _message_with_analysis(info) -> str:
    """The stop message, updated by an `analysis` event written after it (`station analyze`)."""
    latest = info.reanalysis
    if latest is None:
        return info.message
    acquired = info.message.split("; analysis", 1)[0]
    when = str(latest.get("t_utc", ""))[:19]
    if latest.get("ok"):
        return f"{acquired}; re-analysed {when}: ok"
    return f"{acquired}; re-analysed {when}: failed: {latest.get('message', '')}"


@main.command("runs")
@click.argument("directory", type=PATH)
@click.option("--verify", "verify_files", is_flag=True, help="check every run's checksums too")
def runs(directory: Path, verify_files: bool) -> None:
    """List the runs in DIRECTORY (by folder, with their run id) and their status; crashed
    runs are flagged. With --verify, a column says whether each run's files match the
    checksums recorded when they were written (`station verify`)."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from station.integrity import verify_run
    from station.runfile import list_runs

    infos = list_runs(directory)
    table = Table(title=f"runs in {directory}")
    columns = ["run (folder)", "run id", "procedure", "status", "steps", "started (UTC)"]
    for column in [*columns, *(["verify"] if verify_files else []), "message"]:
        table.add_column(column)
    for info in infos:
        status = info.status
        if info.crashed:
            status = "[bold red]CRASHED[/] (resume with --resume)"
        row = [
            escape(info.folder),
            escape(info.run_id),
            info.procedure,
            status,
            str(info.n_steps),
            info.started_utc,
        ]
        if verify_files:
            row.append(_verify_column(verify_run(info.path)))
        table.add_row(*row, escape(_message_with_analysis(info)[:90]))
    Console(width=200).print(table)
    if not infos:
        click.echo("no runs found")


def _verify_column(reports) -> str:
    """One cell of `station runs --verify`: OK (n files), BROKEN: first problem, not indexed."""
    from rich.markup import escape

    broken = [r for r in reports if not r.ok and r.indexed]
    if broken:
        rel, text = broken[0].problems[0]
        n = sum(len(r.problems) for r in broken)
        return f"[bold red]BROKEN[/] ({n}): {escape(rel)}: {escape(text[:40])}"
    if not any(r.indexed for r in reports):
        return "not indexed"
    return f"OK ({sum(r.n_files for r in reports if r.indexed)} files)"


@main.command("verify")
@click.argument("targets", nargs=-1, required=True, type=PATH)
def verify(targets: tuple[Path, ...]) -> None:
    """Check the files of each run folder (or run export file: .h5, .fits) against the
    SHA-256 recorded when they were written; name each missing, truncated or altered file.
    Exits 1 if any file is damaged. A run written before the index existed is "not indexed"."""
    from station.errors import RunFileDamaged
    from station.integrity import VerifyReport, verify_run

    broken = 0
    for target in targets:
        try:
            if target.is_dir():
                reports = verify_run(target)
            else:
                reports = [_verify_export(target)]
        except RunFileDamaged as error:
            reports = [VerifyReport(target, problems=[(str(target), error.problem)])]
        for report in reports:
            for line in report.lines():
                if report.ok:
                    click.echo(line)
                else:
                    click.secho(line, fg="red")
            broken += 0 if report.ok else 1
    if broken:
        click.secho(
            f"{broken} damaged; restore the files named above from the run's export or a "
            "backup (`station import --hdf5 FILE --out RUN` rebuilds a run from its export)",
            fg="red",
            err=True,
        )
        sys.exit(1)


def _check_run_files(run_dir: Path, steps: bool = False) -> None:
    """Before a command writes anything: read every file of the run (and of its sub-runs)
    that the command reads (`Run.check_readable`); a damaged one raises `RunFileDamaged`."""
    from station.integrity import sub_runs
    from station.runfile import HEADER_FILE, Run

    run_dir = Path(run_dir)
    own = (run_dir / HEADER_FILE).exists() or (run_dir / "checksums.jsonl").is_file()
    folders = [child for child in sub_runs(run_dir) if (child / HEADER_FILE).exists()]
    if own and (run_dir / HEADER_FILE).exists() or not folders:
        folders.insert(0, run_dir)
    for folder in folders:
        if _foreign_header(folder):
            continue  # not written by this station (no format key): the report reads it as is
        Run.open(folder).check_readable(steps=steps)


def _foreign_header(folder: Path) -> bool:
    """A readable run.json of another writer, in a folder without a checksum index."""
    import json

    from station.runfile import HEADER_FILE

    if (folder / "checksums.jsonl").is_file():
        return False
    try:
        header = json.loads((folder / HEADER_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(header, dict) and "format" not in header and header != {}


def _verify_export(path: Path):
    """`station verify FILE`: an HDF5 or one-file FITS run export."""
    from station.errors import RunFileDamaged
    from station.run_fits import is_fits, verify_fits_run
    from station.run_hdf5 import is_hdf5, verify_hdf5

    if not path.exists():
        raise RunFileDamaged(path, "no such run folder or export file")
    if is_hdf5(path) or path.suffix.lower() in (".h5", ".hdf5"):
        return verify_hdf5(path)
    if is_fits(path) or path.suffix.lower() in (".fits", ".fit"):
        return verify_fits_run(path)
    raise RunFileDamaged(path, "neither a run folder nor an HDF5 or FITS run export")


@main.command("analyze")
@click.argument("run_dir", type=PATH)
@click.option(
    "-p",
    "--param",
    "params",
    multiple=True,
    help="analysis parameter KEY=VALUE (e.g. algorithms=cog,gauss or model=brown; "
    "`station procedures` marks them), recorded in the results",
)
@_procedure_file_option
@click.option("--no-report", is_flag=True)
def analyze(
    run_dir: Path,
    params: tuple[str, ...],
    procedure_file: str | None,
    no_report: bool,
) -> None:
    """Recompute the results of RUN_DIR from its raw data alone (no devices)."""
    from station.app.runner import reanalyze

    section = reanalyze(
        run_dir,
        _parse_params(params),
        report=not no_report,
        procedure_file=procedure_file,
    )
    click.echo(f"results written to {run_dir / 'results.json'} ({len(section)} keys)")


@main.command("import")
@_path_option(
    "--frames", "frames_dir", help="folder of the recorded frames (16-bit TIFF, FITS or .npy)"
)
@_path_option("--poses", "poses_csv", help="CSV of stage poses, one row per frame (docs/import.md)")
@_path_option("--config", "config_file", help="bench config the frames were taken with")
@_path_option(
    "--hdf5",
    "hdf5_file",
    help="a run exported by `station export RUN --format hdf5` (instead of the four above)",
)
@_path_option(
    "--fits-run",
    "fits_run_file",
    help="a run exported by `station export RUN --format fits-run` (instead of the four above; "
    "its results are recomputed)",
)
@_path_option("--out", "out_dir", required=True, help="run directory")
@click.option("--procedure", help="procedure whose analysis the data are for")
@click.option("-p", "--param", "params", multiple=True, help="procedure parameter KEY=VALUE")
@click.option("--no-report", is_flag=True, help="do not write the report at the end")
def import_frames(
    frames_dir: Path | None,
    poses_csv: Path | None,
    config_file: Path | None,
    hdf5_file: Path | None,
    fits_run_file: Path | None,
    out_dir: Path,
    procedure: str | None,
    params: tuple[str, ...],
    no_report: bool,
) -> None:
    """Turn externally recorded frames and their stage poses into a run, and analyse it;
    or restore a run exported as one file (--hdf5 FILE or --fits-run FILE, --out RUN)."""
    from station.app.importer import import_run
    from station.errors import AnalysisError

    frame_options = {
        "--frames": frames_dir,
        "--poses": poses_csv,
        "--config": config_file,
        "--procedure": procedure,
        "-p": params or None,
    }
    if hdf5_file is not None or fits_run_file is not None:
        extra = [key for key, value in frame_options.items() if value is not None]
        if hdf5_file is not None and fits_run_file is not None:
            extra.append("--fits-run")
        _import_run_file(hdf5_file, fits_run_file, out_dir, extra, report=not no_report)
        return
    del frame_options["-p"]
    missing = [key for key, value in frame_options.items() if value is None]
    if missing:
        raise ConfigError(
            [f"{key}: required (or give --hdf5 FILE or --fits-run FILE)" for key in missing], "cli"
        )
    outcome = import_run(
        frames_dir,
        poses_csv,
        config_file,
        out_dir,
        procedure,
        _parse_params(params),
        report=not no_report,
    )
    click.echo(
        f"imported {outcome.n_frames} frames as {outcome.n_steps} steps into {outcome.run_dir}"
    )
    if outcome.analysis_error:
        raise AnalysisError(
            f"analysis of {outcome.run_dir} failed: {outcome.analysis_error}; the imported data "
            f"are kept: fix the parameters and run `station analyze {outcome.run_dir}`"
        )
    click.echo(f"results written to {outcome.run_dir / 'results.json'}")


@main.command("study")
@click.argument("procedure", required=False)
@_path_option("--config", "config_file", help="bench config")
@click.option("--trials", type=click.IntRange(1, 100000), default=None, help="number of trials")
@_directory_options("study", Path("studies"), "finish the missing trials of this study")
@click.option("--scheduler", default=None, help="Dask scheduler tcp://HOST:PORT (default: local)")
@click.option("--workers", type=click.IntRange(1, 256), default=2, show_default=True)
@click.option("--seed", "base_seed", type=int, default=None, help="base seed (default: [sim] seed)")
@_path_option("--keep-runs", default=None, help="keep trial runs")
@click.option(
    "--stage-error-factor",
    type=click.FloatRange(0.0, 1000.0),
    default=None,
    help="the simulated stage's errors are F times what [stage] states (default 1)",
)
@click.option("-p", "--param", "params", multiple=True, help="procedure parameter KEY=VALUE")
def study(
    procedure: str | None,
    config_file: Path | None,
    trials: int | None,
    out_dir: Path,
    name: str | None,
    resume_dir: Path | None,
    scheduler: str | None,
    workers: int,
    base_seed: int | None,
    keep_runs: Path | None,
    stage_error_factor: float | None,
    params: tuple[str, ...],
) -> None:
    """Monte-Carlo study of PROCEDURE: N simulated replicas and the coverage of the stated
    uncertainties (docs/study.md)."""
    from station.app import study as studies
    from station.integrity import sync_written
    from station.report.study import write_study_report
    from station.runfile import new_run_id, run_path

    if resume_dir is not None:
        if procedure or config_file or trials or params or stage_error_factor is not None:
            raise ConfigError(
                [
                    "--resume: a resumed study keeps its procedure, config, trials, parameters "
                    "and stage error factor"
                ],
                "command line",
            )
        study_dir = Path(resume_dir)
        header = studies.open_study(study_dir)
    else:
        problems = [
            text
            for missing, text in (
                (procedure is None, "PROCEDURE: name the procedure to study (e.g. distortion)"),
                (config_file is None, "--config: give the simulated bench config"),
                (trials is None, "--trials: give the number of trials"),
            )
            if missing
        ]
        if problems:
            raise ConfigError(problems, "command line")
        config = load_bench_config(config_file, procedure)
        study_dir = run_path(out_dir, name or new_run_id(f"study-{procedure}"))
        header = studies.create_study(
            study_dir,
            procedure,
            config,
            trials,
            _parse_params(params),
            base_seed,
            1.0 if stage_error_factor is None else stage_error_factor,
        )
    click.echo(f"study {study_dir}: {header['trials']} trials of {header['procedure']}")

    def _progress(record, n_done, n_total):
        state = record["status"]
        click.echo(
            f"  trial {record['trial']:6d} {state:6s} {record['seconds']:7.1f} s  "
            f"({n_done}/{n_total})"
        )

    results = studies.run_trials(
        study_dir,
        header,
        scheduler=scheduler,
        workers=workers,
        keep_runs=keep_runs,
        on_trial=_progress,
    )
    summary, z_values = studies.summarize(study_dir, header, results)
    started = time.time()
    page = write_study_report(study_dir, summary, z_values)
    sync_written(study_dir, "report", started)  # its files, in the study's checksum index
    for verdict in summary["verdicts"]:
        click.echo(("  " if verdict["ok"] else "! ") + verdict["text"])
    click.echo(f"report: {page}")


@main.command("compare")
@click.argument("calibration_a", type=PATH)
@click.argument("calibration_b", type=PATH)
@click.option(
    "--k",
    "coverage_k",
    type=float,
    default=2.0,
    show_default=True,
    help="coverage factor of the change test",
)
@click.option("--json", "as_json", is_flag=True, help="print the comparison as JSON")
def compare(calibration_a: Path, calibration_b: Path, coverage_k: float, as_json: bool) -> None:
    """Change of every calibrated quantity from CALIBRATION_A to CALIBRATION_B (calibration.json
    files or distortion runs) against their combined uncertainty."""
    import json

    from station.app.runner import calibration_reader
    from station.compare import compare_calibrations

    result = compare_calibrations(calibration_a, calibration_b, calibration_reader(), coverage_k)
    if as_json:
        click.echo(json.dumps(result, indent=2))
        return
    click.echo(f"{'quantity':28s} {'A':>14s} {'B':>14s} {'B - A':>12s} {'u_c':>10s} {'/u_c':>7s}")
    for c in result["changes"]:
        flag = "  CHANGED" if c["changed"] else ""
        click.echo(
            f"{c['name']:28s} {c['a']:14.8g} {c['b']:14.8g} {c['change']:+12.4g} "
            f"{c['combined_sigma']:10.3g} {c['change_over_sigma']:+7.2f}{flag}"
        )
    for note in result["notes"]:
        click.echo(f"note: {note}")
    stated = result["uncertainty"]
    click.echo(f"u of focal length and principal point: A {stated['a']}, B {stated['b']}")
    changed = result["changed"]
    click.echo(
        f"{len(changed)} of {len(result['changes'])} quantities changed by more than "
        f"{coverage_k:g} u_c" + (f": {', '.join(changed)}" if changed else "")
    )


def _import_run_file(
    hdf5_file: Path | None,
    fits_run_file: Path | None,
    out_dir: Path,
    extra: list[str],
    *,
    report: bool,
) -> None:
    """`station import --hdf5 / --fits-run`: restore the exported run. An HDF5 export comes
    back as it was, results included; a FITS run holds none, so they are recomputed."""
    from station.app.runner import reanalyze, write_report_safely
    from station.run_fits import restore_fits_run
    from station.run_hdf5 import restore_hdf5

    option = "--hdf5" if hdf5_file is not None else "--fits-run"
    if extra:
        raise ConfigError(
            [
                f"{key}: not used with {option} (the file holds config, procedure and params)"
                for key in extra
            ],
            "cli",
        )
    if hdf5_file is not None:
        run = restore_hdf5(hdf5_file, out_dir)
        if report:
            write_report_safely(run.path)
        click.echo(f"restored {run.n_steps} steps of run {run.run_id} into {run.path}")
        click.echo(f"results as exported; `station analyze {run.path}` recomputes them")
        return
    run = restore_fits_run(fits_run_file, out_dir)
    click.echo(f"restored {run.n_steps} steps of run {run.run_id} into {run.path}")
    reanalyze(run.path, report=report)
    click.echo(f"results recomputed from the raw data into {run.results_path}")


@main.command("export")
@click.argument("run_dir", type=PATH)
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(["hdf5", "fits-run", "frames"]),
    help="hdf5: the whole run in one file; fits-run: one FITS file, one HDU per step; "
    "frames: one file per frame + poses.csv (the input of `station import`)",
)
@_path_option(
    "--out",
    default=None,
    help="output file (a folder for frames); default RUN.h5, RUN.fits or RUN-frames beside RUN",
)
@click.option(
    "--frame-format",
    default="npy",
    type=click.Choice(["npy", "tiff", "fits"]),
    help="file type of each frame with --format frames",
)
def export(run_dir: Path, fmt: str, out: Path | None, frame_format: str) -> None:
    """Write RUN_DIR as one file that travels (docs/run-format.md) or as importable frames."""
    run_dir = Path(run_dir)
    suffix = {"hdf5": ".h5", "fits-run": ".fits", "frames": "-frames"}[fmt]
    out = out if out is not None else run_dir.parent / f"{run_dir.resolve().name}{suffix}"
    if fmt == "hdf5":
        from station.run_hdf5 import export_hdf5

        written = export_hdf5(run_dir, out)
    elif fmt == "fits-run":
        from station.run_fits import export_fits_run

        written = export_fits_run(run_dir, out)
    else:
        from station.app.frame_export import export_run_frames

        written = export_run_frames(run_dir, out, file_format=frame_format)
    click.echo(f"exported {run_dir} to {written}")


@main.command("report")
@click.argument("run_dir", type=PATH)
@_procedure_file_option
@click.option("--pdf", is_flag=True, help="also print report/report.pdf (needs Chromium)")
def report(run_dir: Path, procedure_file: str | None, pdf: bool) -> None:
    """Write the HTML/JSON/PNG report of RUN_DIR (a run, or a folder of runs)."""
    from station.app.runner import procedure_class, write_report_recorded

    _check_run_files(run_dir)
    extra = [procedure_class(procedure_file)] if procedure_file else []
    paths = write_report_recorded(run_dir, *extra)
    click.echo(f"report: {getattr(paths, 'html', paths)}")
    if pdf:
        from station.report.pdf import write_report_pdf

        click.echo(f"pdf: {write_report_pdf(run_dir)}")


@main.command("sky")
@click.argument("frames_dir", type=PATH)
@_path_option(
    "--calibration", required=True, help="the distortion run whose calibration.json is checked"
)
@_path_option("--out", "out_dir", required=True)
@_path_option(
    "--truth", default=None, help="truth.json of simulated frames (scored in the section's `truth`)"
)
@click.option("--site", default="", help="LAT,LON,H_M of a ground site (deg, deg, m)")
@click.option("--pressure-hpa", "pressure_hpa", default=0.0, type=float)
@click.option("--temperature-c", "temperature_c", default=10.0, type=float)
@click.option("--no-report", "no_report", is_flag=True, help="skip the HTML report")
def sky(frames_dir, calibration, out_dir, truth, site, pressure_hpa, temperature_c, no_report):
    """Check a calibration on sky frames: identify, fit attitudes, score three camera models."""
    from station.app.sky_check import run_sky

    if site and not pressure_hpa > 0:
        raise ConfigError(["--site needs the weather: --pressure-hpa P --temperature-c T"], "cli")
    outcome = run_sky(frames_dir, calibration, out_dir, truth=truth, site=site,
                      pressure_hpa=pressure_hpa, temperature_c=temperature_c,
                      report=not no_report)  # fmt: skip
    click.echo(f"sky run {outcome.run_dir}: {outcome.sky_frames} sky frames, "
               f"{outcome.dark_frames} darks")  # fmt: skip
    if outcome.analysis_error:
        click.secho(f"analysis failed: {outcome.analysis_error}", fg="red", err=True)
        sys.exit(1)


@main.command("demo")
@_path_option("--out", "out_dir", default=Path("demo-output"))
@_progress_option
@click.option("--quick", is_flag=True, help="the test presets' reduced scans, under a minute")
def demo(out_dir: Path, progress_mode: str, quick: bool) -> None:
    """The main job on both shipped simulated benches, with an index page of the reports."""
    from station.app.demo import run_demo

    index = run_demo(out_dir, progress_mode=progress_mode, quick=quick)
    from station.errors import BrowserMissing
    from station.report.pdf import write_report_pdfs

    try:  # the runs and their HTML reports are done: a missing browser only costs the PDFs
        reports = sorted(page.parents[1] for page in out_dir.glob("*/report/index.html"))
        for pdf in write_report_pdfs(reports):
            click.echo(f"pdf: {pdf}")
    except BrowserMissing as missing:
        click.secho(f"no PDFs written: {missing}", fg="yellow")
    click.secho(f"demo done: open {index}", fg="green")
