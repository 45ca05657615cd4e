"""The certificate's summary: what was calibrated, on which sensor and bench, with which result.

Every figure is ``value ± U (k = 2)`` with its unit (`station.report.numbers`); where U is larger
than the value it qualifies, one line says why. Reads results sections as data, tolerating any
missing key. Sky checks (procedure ``sky``) are found beside the calibration run: a sky run
records the calibration run it used (``calibration_run`` in its run.json, or its results, read
by the procedure's own `calibration_check`, handed in by the application).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from station.report.html import DASH, Note, Table, Unbroken
from station.report.numbers import dof, exceeds, finite, plain, value_with_u
from station.report.rundata import (
    CheckReader,
    ReportedProcedure,
    RunData,
    calibration_checkers,
    calibration_runs,
    error_text,
)
from station.report.signoff import Check
from station.runfile import HEADER_FILE, RESULTS_FILE

SKY_KINDS = ("calibrated", "classic", "self_calibrated")
MAX_SIBLINGS = 500  # directories looked at beside a calibration run
MAX_JSON_BYTES = 20_000_000
FIGURE_HEADERS = ["figure", "value ± U (k = 2)", "note"]


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _ok(section: Any) -> bool:
    return isinstance(section, dict) and "error" not in section


@dataclass(frozen=True)
class SkyCheck:
    """One sky run that used a calibration of this report: its pooled star residual RMS."""

    run: str
    residual_rms_arcsec: dict[str, float | None]
    calibration_run: str


# --- identity --------------------------------------------------------------------------------


def _config_table(runs: list[RunData], section: str) -> dict[str, Any]:
    for run in runs:
        table = run.config.get(section)
        if isinstance(table, dict) and table:
            return table
    return {}


def _first_meta(runs: list[RunData], key: str) -> Any:
    for run in runs:
        value = run.meta.get(key)
        if value not in (None, ""):
            return value
    return None


def _device_line(runs: list[RunData], name: str) -> str:
    """Identity as the device reported it, serial number and calibration date (config)."""
    identity = None
    for run in runs:
        identity = identity or _dict(run.meta.get("bench")).get(name)
    table = _config_table(runs, name)
    serial = table.get("serial_number") or "serial not stated"
    date = table.get("calibration_date")
    date_text = f"calibrated {date}" if date else "calibration date not stated"
    return f"{identity or 'identity not recorded'}; {serial}; {date_text}"


def identity_table(runs: list[RunData]) -> Table:
    """Sensor, bench, devices, operator and runs: who and what this certificate is about."""
    sensor = _config_table(runs, "sensor")
    serial = _first_meta(runs, "sensor_serial") or sensor.get("serial_number") or "not stated"
    bench = _first_meta(runs, "bench_name") or _config_table(runs, "station").get("name")
    simulated = any(_dict(r.meta.get("bench")).get("simulated") for r in runs)
    camera = None
    for run in runs:
        camera = camera or _dict(run.meta.get("bench")).get("camera")
    created = str(_first_meta(runs, "created_utc") or _first_meta(runs, "created") or DASH)
    if "T" in created:
        created = created.replace("T", " ").split(".")[0].rstrip("Z") + " UTC"
    pairs = [
        ("sensor", f"{sensor.get('name') or 'name not stated'}, serial {serial}"),
        ("bench", f"{bench or 'not named'}" + (" (SIMULATED: no hardware)" if simulated else "")),
        ("camera", camera or "not recorded"),
        ("stage", _device_line(runs, "stage")),
        ("operator", _first_meta(runs, "operator") or "not recorded"),
        ("collimator", _device_line(runs, "collimator")),
        ("run date", created),
        ("runs", ", ".join(f"{r.title} ({r.status.status})" for r in runs)),
    ]
    rows = [
        [*pairs[i], *(pairs[i + 1] if i + 1 < len(pairs) else ("", ""))]
        for i in range(0, len(pairs), 2)
    ]
    return Table([], rows, "sensor and bench", "identity")


# --- figures ---------------------------------------------------------------------------------


def budget_figure(
    budgets: dict[str, Any], key: str, label: str, notes: list[str], note: str = ""
) -> list[Any] | None:
    """A figure row from budget `key`: value ± U unit; a line in `notes` when U > value."""
    budget = _dict(budgets.get(key))
    if not budget:
        return None
    value, big_u = budget.get("value"), budget.get("expanded_uncertainty")
    unit = str(budget.get("unit") or "")
    text = value_with_u(value, big_u, unit)
    nu = budget.get("effective_dof")
    row_note = note or f"ν_eff {dof(nu)}"
    if exceeds(value, big_u):
        notes.append(_why_u_exceeds(label, budget, unit))
    return [label, text, row_note]


def _why_u_exceeds(label: str, budget: dict[str, Any], unit: str) -> str:
    """One line: why U is larger than the value (the dominant contribution, what it means)."""
    value = finite(budget.get("value")) or 0.0
    big_u = finite(budget.get("expanded_uncertainty")) or 0.0
    lines = [c for c in budget.get("contributions") or [] if isinstance(c, dict)]
    top = max(lines, key=lambda c: finite(c.get("standard_uncertainty")) or 0.0, default=None)
    cause = ""
    if top is not None:
        u_top = plain(finite(top.get("standard_uncertainty")), unit, 2)
        cause = f"U is dominated by {top.get('name')} (u = {u_top})"
    else:
        cause = "U is larger than the value"
    if value >= 0 and ("rms" in str(budget.get("quantity", "")) or "RMS" in label):
        bound = plain(value + big_u, unit, 2)
        meaning = f"this value is not resolved from 0: the data bound it below {bound}"
    else:
        meaning = "the value is not distinguishable from 0 at k = 2"
    return f"{label}: {cause}; {meaning}."


def sky_figures(checks: list[SkyCheck]) -> list[list[Any]]:
    rows = []
    for check in checks:
        rms = check.residual_rms_arcsec
        parts = [
            f"{kind.replace('_', '-')} {plain(rms.get(kind), 'arcsec', 3)}"
            for kind in SKY_KINDS
            if rms.get(kind) is not None
        ]
        rows.append(
            [
                "sky check: star residual RMS (pooled)",
                "; ".join(parts) or DASH,
                f"sky run {check.run}, with calibration {check.calibration_run}",
            ]
        )
    return rows


def figures_table(
    runs: list[RunData], sky: list[SkyCheck], procedures: Sequence[ReportedProcedure]
) -> tuple[Table | None, list[str]]:
    """The calibrated products of every run, from each handed-in procedure's
    `summary_figures`, and the one-line notes (U > value)."""
    rows: list[list[Any]] = []
    notes: list[str] = []
    for run in runs:
        for procedure in procedures:
            section = run.results.get(procedure.name)
            if procedure.summary_figures is None or section is None:
                continue
            if _ok(section):
                rows += procedure.summary_figures(section, notes)
            else:
                error = section.get("error") if isinstance(section, dict) else "not an object"
                label = f"{procedure.name} ({run.title})"
                rows.append([label, "analysis failed", error_text(error)])
    rows += sky_figures(sky)
    if not rows:
        return None, notes
    rows = [[label, Unbroken(str(value)), note] for label, value, note in rows]
    caption = "calibrated products: value ± expanded uncertainty U (k = 2, about 95 %)"
    return Table(FIGURE_HEADERS, rows, caption, "figures"), notes


def _merged(notes: list[str]) -> list[str]:
    """Notes that differ only in their label (``... x (alg): why``, ``... y (alg): why``) as one
    line naming both labels."""
    by_reason: dict[str, list[str]] = {}
    for note in notes:
        label, _, reason = note.partition(": ")
        by_reason.setdefault(reason, []).append(label)
    return [f"{' and '.join(labels)}: {reason}" for reason, labels in by_reason.items()]


def acceptance_table(checks: list[Check]) -> Table:
    rows = [
        [
            c.name,
            c.run,
            f"{c.value:.4g} {c.unit}".strip() if c.value is not None else DASH,
            f"≤ {c.limit:g} {c.unit}".strip() if c.limit is not None else DASH,
            c.verdict,
            c.note,
        ]
        for c in checks
    ]
    caption = (
        "acceptance limits ([acceptance] of config.toml); decision rule: the measured value "
        "against the limit, U not subtracted (simple acceptance), a value at the limit passes"
    )
    headers = ["quantity", "run", "measured", "limit", "verdict", "note"]
    return Table(headers, rows, caption, "wide")


def headline(runs: list[RunData], checks: list[Check]) -> str:
    """One line beside the verdict: what was calibrated and how many limits pass."""
    done = list(dict.fromkeys(name for r in runs for name in r.results))
    passed = sum(c.verdict == "PASS" for c in checks)
    applicable = [c for c in checks if c.verdict != "N/A"]
    ok = sum(r.status.status == "success" for r in runs)
    line = (
        f"{', '.join(done) or 'no results'}: {ok} of {len(runs)} runs ended in success; "
        f"{passed} of {len(applicable)} acceptance checks pass"
    )
    if len(applicable) < len(checks):
        line += f" ({len(checks) - len(applicable)} not applicable to these runs)"
    return line


def summary_blocks(
    runs: list[RunData],
    checks: list[Check],
    sky: list[SkyCheck],
    procedures: Sequence[ReportedProcedure],
) -> list:
    """Blocks of the summary section, in reading order (`procedures`: those handed in)."""
    blocks: list = [identity_table(runs)]
    figures, notes = figures_table(runs, sky, procedures)
    if figures is not None:
        blocks.append(figures)
    else:
        blocks.append(Note("no calibrated product in these runs (see the sections below)", "warn"))
    blocks += [Note(line, "info") for line in _merged(notes)]
    if calibration_runs(runs, procedures) and not sky:
        blocks.append(
            Note("no sky check found beside this calibration (procedure sky, same output folder)")
        )
    blocks.append(acceptance_table(checks))
    return blocks


# --- sky runs beside the calibration ---------------------------------------------------------


def _read_small_json(path: Path) -> dict[str, Any]:
    try:
        if not path.is_file() or path.stat().st_size > MAX_JSON_BYTES:
            return {}
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def _names_of(run: RunData) -> set[str]:
    """What a sky run may record as its calibration run: the path, its name, the run id."""
    names = {str(run.run_dir), run.run_dir.name}
    try:
        names.add(str(run.run_dir.resolve()))
    except OSError:
        pass
    if run.meta.get("run_id"):
        names.add(str(run.meta["run_id"]))
    return names


def _recorded_calibration(meta: dict[str, Any], recorded_in_results: str, base: Path) -> set[str]:
    params = _dict(meta.get("params"))
    recorded = (
        meta.get("calibration_run")
        or recorded_in_results  # what `station sky` records in its results
        or _dict(params.get("calibration")).get("value")  # its parameter in run.json
    )
    if isinstance(recorded, dict):
        recorded = recorded.get("path") or recorded.get("run_id") or recorded.get("name")
    if not isinstance(recorded, str) or not recorded:
        return set()
    out = {recorded, Path(recorded).name}
    for folder in (base, base.parent):  # relative to the sky run, or to its output folder
        try:
            out.add(str((folder / recorded).resolve()))
        except OSError:
            pass
    return out


def _sky_check(
    run_dir: Path,
    label: str,
    meta: dict[str, Any],
    results: dict[str, Any],
    calibrations: list[RunData],
    checkers: Mapping[str, CheckReader],
) -> SkyCheck | None:
    """The run's check of one of `calibrations`, read by its procedure's own reader."""
    for section_name, read in checkers.items():
        section = results.get(section_name)
        figures = read(section) if _ok(section) else None
        if figures is None:
            continue
        recorded = _recorded_calibration(meta, figures.calibration_run, run_dir)
        match = next((c for c in calibrations if recorded & _names_of(c)), None)
        if match is not None:
            rms = figures.residual_rms_arcsec
            return SkyCheck(label, {kind: finite(rms.get(kind)) for kind in SKY_KINDS}, match.title)
    return None


FULL_RUN_FILE = "full.json"  # the parent folder of a `station run full`


def find_sky_checks(runs: list[RunData], procedures: Sequence[ReportedProcedure]) -> list[SkyCheck]:
    """Sky runs whose recorded calibration run is one of `runs` (a distortion run): those among
    `runs` and those beside any of `runs` in its output folder (beside a full run too), read by
    the `calibration_check` of the handed-in `procedures`. Unreadable or foreign directories are
    skipped without a word: a sky check is extra evidence, never a failure."""
    calibrations = calibration_runs(runs, procedures)
    checkers = calibration_checkers(procedures)
    if not calibrations or not checkers:
        return []
    found: dict[str, SkyCheck] = {}
    seen: set[Path] = set()
    for run in runs:
        check = _sky_check(run.run_dir, run.title, run.meta, run.results, calibrations, checkers)
        if check:
            found[check.run] = check
        seen.add(run.run_dir.resolve())
    folders = {r.run_dir.resolve().parent for r in runs}  # a full run: its sub-runs too
    # the parts of a full run sit in its folder: the sky checks sit beside that folder
    folders |= {f.parent for f in folders if (f / FULL_RUN_FILE).is_file()}
    for folder in sorted(folders):
        try:
            children = sorted(p for p in folder.iterdir() if p.is_dir())[:MAX_SIBLINGS]
        except OSError:
            continue
        for child in children:
            if child.resolve() in seen or not (child / HEADER_FILE).is_file():
                continue
            meta = _read_small_json(child / HEADER_FILE)
            results = _read_small_json(child / RESULTS_FILE)
            label = str(meta.get("run_id") or child.name)
            check = _sky_check(child, label, meta, results, calibrations, checkers)
            if check and label not in found:
                found[label] = check
    return list(found.values())
