"""`station study`: Monte-Carlo replicas of a procedure on the simulated bench (GUM-S1, JCGM 101).

A study runs N trials of one procedure. Trial ``k`` is the config with its simulator seed set to
``base_seed + k`` and the truth perturbed within the config's stated operator-side uncertainties
(`perturbed_config`): each replica gets its own noise, stage errors, mounting and lamp drift. The
stated uncertainties of every trial are then checked against its known truth (coverage,
`station.analysis.coverage`).

Trials run on Dask distributed: a `LocalCluster` on this machine by default (workers bound to
127.0.0.1, one thread each, ``OMP_NUM_THREADS=1``), or an existing scheduler given by address.

Study directory (crash-safe like a run, docs/study.md):
- ``study.json``: what was asked (procedure, parameters, trials, base seed, the resolved config);
- ``trials/NNNNNN.json``: one file per finished trial, written atomically when it completes
  (status ``done`` with the scored quantities and the perturbation, or ``failed`` with the error);
- ``summary.json`` and ``report/index.html`` (with histogram PNGs), written at the end.
A study killed at any point keeps every finished trial; ``--resume`` runs the missing ones.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
import tomllib
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from procedures.registry import FULL_RUN_ORDER, PROCEDURES
from station import integrity
from station.config import BenchConfig, load_config_dict, load_config_text
from station.errors import ConfigError, RunFileDamaged, RunFileError, StationError
from station.files import atomic_write_text, dumps, utc_now_iso
from station.runfile import create_index

log = logging.getLogger(__name__)

STUDY_FORMAT = "star-calibration-station/study"
STUDY_FILE = "study.json"
TRIALS_DIR = "trials"
SUMMARY_FILE = "summary.json"
TRIAL_NAME = "{:06d}.json"


class StudyError(StationError):
    """A study cannot start or go on (bad directory, unreachable scheduler, unknown procedure)."""


# the procedures a study can score (those that declare `study_scored`)
STUDIED = tuple(name for name, cls in PROCEDURES.items() if cls.study_scored is not None)
# pairs of quantities whose joint 2-D region coverage the study reports
REGIONS: dict[str, tuple[str, str]] = {
    "principal_point": ("principal_point_x", "principal_point_y")
}


# ---------------------------------------------------------------- the replicas


def perturbed_config(
    config_data: dict[str, Any], base_seed: int, k: int, stage_error_factor: float = 1.0
) -> tuple[dict, dict]:
    """Trial ``k``'s config (a new dict) and the record of what was perturbed.

    - noise: ``[sim] seed = base_seed + k``;
    - stage: the simulated stage's errors are `stage_error_factor` times the stated ``[stage]
      accuracy_um`` and ``accuracy_urad`` (else ``repeatability_urad``) where given (each trial
      draws its own errors from its seed); a factor other than 1 builds a stage worse (or
      better) than its data sheet, which the procedures, reading only ``[stage]``, do not know;
    - mounting: the true misalignment is drawn about the configured one with the stated
      ``[bench] mounting_tolerance_deg`` (1 sigma per axis);
    - lamp drift: the simulated collimator drifts with the stated
      ``[collimator] intensity_stability`` (relative amplitude).
    Perturbations whose specification the config does not state are not applied (and the
    record says so).
    """
    data = json.loads(json.dumps(config_data))  # deep copy of plain TOML data
    sim = data.setdefault("sim", {})
    seed = int(base_seed) + int(k)
    sim["seed"] = seed
    rng = np.random.default_rng([int(base_seed), int(k), 7919])
    record: dict[str, Any] = {"seed": seed}
    factor = float(stage_error_factor)
    if not (np.isfinite(factor) and factor >= 0):
        raise StudyError(f"stage error factor must be finite and >= 0, got {stage_error_factor}")
    if factor != 1.0:
        record["stage_error_factor"] = factor
    stage = data.get("stage", {})
    if stage.get("accuracy_um") is not None:
        sim.setdefault("stage", {})["accuracy_um"] = factor * float(stage["accuracy_um"])
        record["stage_accuracy_um"] = factor * float(stage["accuracy_um"])
    angular = stage.get("accuracy_urad", stage.get("repeatability_urad"))
    if angular is not None:
        sim.setdefault("stage", {})["accuracy_urad"] = factor * float(angular)
        record["stage_angular_error_urad"] = factor * float(angular)
    tolerance = data.get("bench", {}).get("mounting_tolerance_deg")
    if tolerance:
        geometry = sim.setdefault("geometry", {})
        nominal = np.asarray(geometry.get("mounting_misalignment_deg", (0.0, 0.0, 0.0)), float)
        drawn = nominal + rng.normal(0.0, float(tolerance), 3)
        geometry["mounting_misalignment_deg"] = [float(v) for v in drawn]
        record["mounting_misalignment_deg"] = geometry["mounting_misalignment_deg"]
    stability = data.get("collimator", {}).get("intensity_stability")
    if stability:
        sim.setdefault("collimator", {})["drift_fraction"] = float(stability)
        record["lamp_drift_fraction"] = float(stability)
    return data, record


def _scratch_folder() -> str | None:
    """Where a trial's run is made: a trial run is scratch (only its record is kept), so an
    in-memory file system (/dev/shm) where the OS has one, which makes the run files' fsyncs
    free; else the default temporary folder."""
    shm = Path("/dev/shm")
    return str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else None


def run_trial(spec: dict[str, Any], k: int) -> dict[str, Any]:
    """One trial, on a worker: run the procedure on its replica, return the scored quantities.

    Never raises for a failing trial: the record then has ``status = "failed"`` and the error.
    The run directory is made in a scratch folder (`_scratch_folder`) and removed unless
    ``spec["keep_runs"]`` names a folder to keep it in.
    """
    from station.app.runner import run_single  # noqa: PLC0415  (workers import lazily)

    started = time.monotonic()
    record: dict[str, Any] = {"trial": int(k), "worker_pid": os.getpid()}
    data, record["perturbation"] = perturbed_config(
        spec["config"], spec["base_seed"], k, spec.get("stage_error_factor", 1.0)
    )
    tmp = Path(tempfile.mkdtemp(prefix=f"study-trial-{k:06d}-", dir=_scratch_folder()))
    try:
        config = load_config_dict(data, f"study trial {k}")
        run_dir = run_single(
            spec["procedure"],
            config,
            tmp,
            dict(spec["params"]),
            name=f"trial-{k:06d}",
            progress_mode="quiet",
            report=False,
        )
        section = json.loads((run_dir / "results.json").read_text())[spec["procedure"]]
        if "error" in section:
            raise RunFileError(section["error"]["message"])
        cls = PROCEDURES[spec["procedure"]]
        quantities = cls.study_scored(section)
        record.update(
            status="done",
            quantities=[q.__dict__ for q in quantities],
        )
        if cls.study_checks is not None:
            record["checks"] = cls.study_checks(section)
        if spec.get("keep_runs"):
            keep = Path(spec["keep_runs"])
            keep.mkdir(parents=True, exist_ok=True)
            shutil.move(str(run_dir), keep / run_dir.name)
    except Exception as error:  # a trial's failure is data, not the end of the study
        record.update(
            status="failed",
            error={
                "type": type(error).__name__,
                "message": str(error),
                "traceback": traceback.format_exc(),
            },
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    record["seconds"] = time.monotonic() - started
    return record


# ---------------------------------------------------------------- the study directory


def trial_path(study_dir: Path, k: int) -> Path:
    return study_dir / TRIALS_DIR / TRIAL_NAME.format(k)


def read_trials(study_dir: Path) -> dict[int, dict[str, Any]]:
    """Every finished trial record, by trial number.

    In a study with a checksum index (``checksums.jsonl``, every study since it exists) a
    trial file is written atomically and recorded, so a recorded one that is missing, altered
    or unreadable is damage: `RunFileDamaged` names it. An unreadable file without a record
    (an older study, or one not written by the station) is skipped, and a resume runs that
    trial again.
    """
    study_dir = Path(study_dir)
    index = integrity.Index(study_dir)
    names = {p.name for p in (study_dir / TRIALS_DIR).glob("*.json")}
    if index.exists:
        prefix = f"{TRIALS_DIR}/"
        names |= {rel[len(prefix) :] for rel in integrity.recorded_under(index, prefix)}
    trials: dict[int, dict[str, Any]] = {}
    for name in sorted(names):
        rel = f"{TRIALS_DIR}/{name}"
        try:
            record = json.loads(integrity.read_checked(study_dir, rel, index).decode("utf-8"))
            trials[int(record["trial"])] = record
        except (RunFileDamaged, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
            if index.exists and index.record(rel) is not None:
                if isinstance(exc, RunFileDamaged):
                    raise
                problem = f"not a trial record ({type(exc).__name__}: {exc})"
                raise RunFileDamaged(study_dir / rel, problem, study_dir) from None
            log.warning("skipping unreadable trial file %s", study_dir / rel)
    return trials


def create_study(
    study_dir: Path,
    procedure: str,
    config: BenchConfig,
    trials: int,
    params: dict[str, Any],
    base_seed: int | None = None,
    stage_error_factor: float = 1.0,
) -> dict[str, Any]:
    """Write ``study.json`` in a new directory; returns the study header. `stage_error_factor`:
    the simulated stage's errors are that many times what ``[stage]`` states
    (`perturbed_config`)."""
    if procedure not in STUDIED:
        raise StudyError(
            f"procedure {procedure!r} has no scored quantities for a study; choose one of "
            f"{sorted(STUDIED)}"
        )
    if not config.is_simulated:
        raise ConfigError(
            ["camera.backend: a study needs the simulated bench (backend = 'sim' everywhere)"],
            "study config",
        )
    if procedure not in FULL_RUN_ORDER[config.bench.mount]:
        supported = [m for m, order in FULL_RUN_ORDER.items() if procedure in order]
        raise StudyError(
            f"procedure {procedure!r} does not run on a {config.bench.mount!r}-mount bench; "
            f"give a config with [bench] mount = one of {supported}"
        )
    factor = float(stage_error_factor)
    if not (np.isfinite(factor) and factor >= 0):
        raise StudyError(f"--stage-error-factor must be finite and >= 0, got {stage_error_factor}")
    if study_dir.exists() and any(study_dir.iterdir()):
        raise StudyError(
            f"{study_dir} exists and is not empty: give a new --out/--name, or --resume it"
        )
    (study_dir / TRIALS_DIR).mkdir(parents=True, exist_ok=True)
    create_index(study_dir)  # every file the study writes is recorded (station verify)
    header = {
        "format": STUDY_FORMAT,
        "format_version": 1,
        "procedure": procedure,
        "trials": int(trials),
        "params": _checked_params(procedure, params),
        "base_seed": int(config.sim.seed if base_seed is None else base_seed),
        "stage_error_factor": factor,
        "config_toml": config.to_toml(),
        "created_utc": utc_now_iso(),
    }
    atomic_write_text(study_dir / STUDY_FILE, dumps(header, indent=2))
    return header


def _checked_params(procedure: str, params: dict[str, Any]) -> dict[str, Any]:
    """`params` as study.json keeps them (lists as JSON arrays), refused here (`ConfigError`,
    an old name with its new one) rather than in every trial."""
    PROCEDURES[procedure](**params)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in params.items()}


def open_study(study_dir: Path) -> dict[str, Any]:
    """The header of an existing study directory."""
    path = Path(study_dir) / STUDY_FILE
    index = integrity.Index(Path(study_dir))
    if not path.exists() and not (index.exists and index.record(STUDY_FILE)):
        raise StudyError(f"{study_dir} is not a study: no {STUDY_FILE}")
    data = integrity.read_checked(Path(study_dir), STUDY_FILE, index)
    try:
        header = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as error:
        raise RunFileDamaged(path, f"unreadable study header ({error})", study_dir) from None
    if not isinstance(header, dict):
        raise RunFileDamaged(path, "wrong types: a study header is a JSON object", study_dir)
    if header.get("format") != STUDY_FORMAT:
        raise StudyError(f"{path}: not a study header (format {header.get('format')!r})")
    return header


def _spec(header: dict[str, Any], keep_runs: Path | None) -> dict[str, Any]:
    config = load_config_text(header["config_toml"], "study.json config")
    return {
        "procedure": header["procedure"],
        # a study begun before the parameter names changed: today's names (the one mapping)
        "params": PROCEDURES[header["procedure"]].current_names(header["params"]),
        "base_seed": header["base_seed"],
        "stage_error_factor": float(header.get("stage_error_factor", 1.0)),
        "config": tomllib.loads(config.to_toml()),
        "keep_runs": str(keep_runs) if keep_runs else None,
    }


# ---------------------------------------------------------------- running on Dask


def connect(scheduler: str | None, workers: int):
    """A Dask client: to ``scheduler`` (``tcp://HOST:PORT``) or to a new local cluster of
    ``workers`` single-threaded worker processes on 127.0.0.1. Returns (client, cluster or None).
    """
    from distributed import Client, LocalCluster  # noqa: PLC0415  (heavy import, only here)

    # Dask logs every connection, worker start and close at INFO on its own handler: dozens of
    # lines around the study's progress. Warnings and errors still show.
    logging.getLogger("distributed").setLevel(logging.WARNING)

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as error:
            raise StudyError(
                f"cannot reach the Dask scheduler at {scheduler} ({error}); start one with "
                f"`dask scheduler` and workers with `dask worker {scheduler}` (docs/study.md), "
                "or leave --scheduler out to use a local cluster"
            ) from None
        return client, None
    import dask  # noqa: PLC0415

    # Dask sets MALLOC_TRIM_THRESHOLD_ in its workers to hand freed memory back to the OS. That
    # also fixes glibc's mmap threshold, so every large temporary array (the pupil model's
    # FFT planes, a full frame) is a fresh mmap with its pages faulted in: a trial then ran
    # about 1.4x slower on a worker than in a plain process, and two workers slowed each other
    # down. The workers keep glibc's default allocator instead (docs/study.md).
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(
            n_workers=int(workers),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
        )
    return Client(cluster), cluster


def run_trials(
    study_dir: Path,
    header: dict[str, Any],
    *,
    scheduler: str | None = None,
    workers: int = 2,
    keep_runs: Path | None = None,
    on_trial: Callable[[dict[str, Any], int, int], None] | None = None,
) -> dict[int, dict[str, Any]]:
    """Run the trials that have no file yet; each record is written as soon as it arrives."""
    from distributed import as_completed  # noqa: PLC0415

    done = read_trials(study_dir)
    pending = [k for k in range(int(header["trials"])) if k not in done]
    if not pending:
        return done
    spec = _spec(header, keep_runs)
    client, cluster = connect(scheduler, workers)
    try:
        futures = [client.submit(run_trial, spec, k, pure=False) for k in pending]
        for future in as_completed(futures):
            record = future.result()
            record["finished_utc"] = utc_now_iso()
            atomic_write_text(trial_path(study_dir, record["trial"]), dumps(record, indent=1))
            done[record["trial"]] = record
            if on_trial is not None:
                on_trial(record, len(done), int(header["trials"]))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return done


# ---------------------------------------------------------------- summary and report

# acceptance bands of a coverage check for about 400 trials (binomial spread 0.023 at 68 %,
# 0.011 at 95 %): the nominal probability +- about 2.5 binomial sd
ONE_SIGMA_BAND = (0.62, 0.74)
U_BAND = (0.92, 0.98)
BAND_TRIALS = 400  # below this many trials the bands are too narrow for the binomial spread


def coverage_verdict(
    name: str,
    label: str,
    trials: int,
    value: float,
    ci: tuple[float, float],
    nominal: float,
    band: tuple[float, float],
) -> dict[str, Any]:
    """Verdict on one coverage figure: from `BAND_TRIALS` trials on, `value` must lie in `band`;
    with fewer, the `nominal` probability must lie in the 95 % interval `ci` of `value` (a
    band that narrow would fail honest sigmas on a small study by the binomial spread alone)."""
    if trials >= BAND_TRIALS:
        ok = bool(band[0] <= value <= band[1])
        rule = f"{'inside' if ok else 'OUTSIDE'} the band {100 * band[0]:.0f}-{100 * band[1]:.0f} %"
    else:
        ok = bool(ci[0] <= nominal <= ci[1])
        rule = (
            f"95 % CI {100 * ci[0]:.0f}-{100 * ci[1]:.0f} %, nominal {100 * nominal:.1f} %: "
            f"{'consistent' if ok else 'NOT consistent'}; the band "
            f"{100 * band[0]:.0f}-{100 * band[1]:.0f} % applies from {BAND_TRIALS} trials"
        )
    return {
        "quantity": name,
        "interval": label,
        "ok": ok,
        "text": f"{name}: {100 * value:.1f} % of {trials} trials within {label} ({rule})",
    }


def _errors(items: list[dict[str, Any]]) -> np.ndarray:
    """Estimate - truth of one quantity over the trials. A quantity scored against the study
    mean (`Quantity`) gets ``(value - mean) * sqrt(n / (n - 1))``: the deviation from the mean of
    the n values has the variance (1 - 1/n) sigma^2, the factor makes it sigma^2, as a deviation
    from the population value would have."""
    if items[0].get("truth", "run") != "study mean":
        return np.array([q["error"] for q in items], float)
    values = np.array([q["value"] for q in items], float)
    finite = np.isfinite(values)
    n = int(finite.sum())
    if n < 2:
        return np.full(len(values), np.nan)
    return (values - values[finite].mean()) * np.sqrt(n / (n - 1))


def flag_rates(done: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """How often each of the run's own consistency checks (trial ``checks``, boolean, True =
    consistent) flagged its trial, with the 95 % Clopper-Pearson interval; ``default
    algorithm.<check>`` pools each trial's check of its own default algorithm."""
    from station.analysis.coverage import binomial_interval  # noqa: PLC0415

    outcomes: dict[str, list[bool]] = {}
    for t in done:
        checks = t.get("checks") or {}
        for key, value in checks.items():
            if isinstance(value, bool):
                outcomes.setdefault(key, []).append(value)
        default = checks.get("default_algorithm")
        for key, value in checks.items():
            if default and key.startswith(f"{default}.") and isinstance(value, bool):
                check = key.split(".", 1)[1]
                outcomes.setdefault(f"default algorithm.{check}", []).append(value)
    rates = []
    for key, values in sorted(outcomes.items()):
        flagged = sum(not v for v in values)
        rates.append(
            {
                "check": key,
                "trials": len(values),
                "flagged": flagged,
                "rate": flagged / len(values),
                "rate_ci95": list(binomial_interval(flagged, len(values))),
            }
        )
    return rates


def summarize(study_dir: Path, header: dict[str, Any], trials: dict[int, dict[str, Any]]):
    """Coverage of every scored quantity over the finished trials; returns (summary, z by name)."""
    from station.analysis.coverage import ONE_SIGMA_PROBABILITY, region_coverage, scalar_coverage

    done = [t for _, t in sorted(trials.items()) if t.get("status") == "done"]
    failed = [t for _, t in sorted(trials.items()) if t.get("status") != "done"]
    by_name: dict[str, list[dict[str, Any]]] = {}
    for t in done:
        for q in t["quantities"]:
            by_name.setdefault(q["name"], []).append(q)
    coverage, z_values, verdicts = [], {}, []
    for name, items in by_name.items():
        errors = _errors(items)
        sigmas = np.array([q["sigma"] for q in items], float)
        c = scalar_coverage(name, items[0]["unit"], errors, sigmas).to_dict()
        c["truth"] = items[0].get("truth", "run")
        coverage.append(c)
        z_values[name] = errors / sigmas
        for label, key, nominal_key, band in (
            ("1 sigma", "within_1_sigma", "nominal_1_sigma", ONE_SIGMA_BAND),
            ("U (k = 2)", "within_U", "nominal_U", U_BAND),
        ):
            verdicts.append(
                coverage_verdict(
                    name, label, c["trials"], c[key], c[f"{key}_ci95"], c[nominal_key], band
                )
            )
    regions = []
    for region, (qx, qy) in REGIONS.items():
        pairs = [
            (
                {q["name"]: q for q in t["quantities"]}.get(qx),
                {q["name"]: q for q in t["quantities"]}.get(qy),
            )
            for t in done
        ]
        pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
        if not pairs:
            continue
        errors = np.array([[a["error"], b["error"]] for a, b in pairs])
        sigmas = np.array([[a["sigma"], b["sigma"]] for a, b in pairs])
        for probability in (ONE_SIGMA_PROBABILITY, 0.9545):
            regions.append(region_coverage(region, errors, sigmas, probability))
    seconds = [t["seconds"] for t in trials.values() if "seconds" in t]
    summary = {
        "study": {k: v for k, v in header.items() if k != "config_toml"},
        "trials_done": len(done),
        "trials_failed": len(failed),
        "failed": [{"trial": t["trial"], "error": t.get("error", {})} for t in failed],
        "median_trial_s": float(np.median(seconds)) if seconds else None,
        "coverage": coverage,
        "regions": regions,
        "flags": flag_rates(done),
        "verdicts": verdicts,
        "written_utc": utc_now_iso(),
    }
    atomic_write_text(Path(study_dir) / SUMMARY_FILE, dumps(summary, indent=2))
    return summary, z_values
