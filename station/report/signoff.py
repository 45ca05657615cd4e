"""Acceptance checks, the overall verdict and the sign-off fields of a report.

Limits come from the ``[acceptance]`` table of the run's config.toml (whose keys the application
checked against the procedures' declared `acceptance_limits` when it loaded the config; a stored
run is read as it is). Each limit is checked against
every run whose results hold the section it needs. Verdicts of a check:
``PASS`` / ``FAIL`` (value <= limit or not), ``N/A`` (needs the simulator's truth, which a real
bench has not), ``MISSING`` (section absent or its analysis failed), ``INVALID`` (limit or value is
not a finite number), ``UNKNOWN`` (a limit name this report does not know: a typo must not pass).

Overall: ``FAIL`` if any check fails; else ``INCOMPLETE`` if a run did not end in success, an
analysis failed, a check could not be evaluated, or there was nothing to check; else ``PASS``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

from station.report.rundata import ReportedProcedure, RunData, error_text

ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
UM_PER_MM = 1000.0


@dataclass(frozen=True)
class Check:
    """One acceptance limit applied to one value of one run."""

    key: str
    name: str
    run: str
    limit: float | None
    value: float | None
    unit: str
    verdict: str
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def as_float(value: Any) -> float | None:
    """`value` as a finite float, else None (bools and strings are not numbers here)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


# A limit's extractor yields (name, value, note) from a results section; value None = missing.
Extracted = Iterator[tuple[str, float | None, str]]


@dataclass(frozen=True)
class LimitSpec:
    """How an ``[acceptance]`` limit reads its values (in `unit`) from a results section.

    A procedure lists its limits by key in `acceptance_limits`; the section is its own.
    """

    unit: str
    extract: Callable[[dict[str, Any]], Extracted]


def known_limits(procedures: Sequence[ReportedProcedure]) -> dict[str, tuple[str, LimitSpec]]:
    """``{limit key: (results section, spec)}`` declared by `procedures`."""
    return {
        key: (procedure.name, spec)
        for procedure in procedures
        for key, spec in procedure.acceptance_limits.items()
    }


def acceptance_limits(runs: list[RunData]) -> dict[str, Any]:
    """The ``[acceptance]`` table: the first run's (the parent of a full run) wins per key."""
    limits: dict[str, Any] = {}
    for run in runs:
        table = run.config.get("acceptance")
        if isinstance(table, dict):
            for key, value in table.items():
                limits.setdefault(str(key), value)
    return limits


def _verdict(limit: float, value: float | None) -> str:
    if value is None:
        return "MISSING"
    return "PASS" if value <= limit else "FAIL"


def evaluate(
    limits: dict[str, Any], runs: list[RunData], procedures: Sequence[ReportedProcedure]
) -> list[Check]:
    """Apply each limit to every run that holds its section (MISSING if none does).

    The limits a key can name are those `procedures` declare (`acceptance_limits`).
    """
    known = known_limits(procedures)
    checks: list[Check] = []
    for key, raw_limit in limits.items():
        if key not in known:
            checks.append(
                Check(
                    key, key, "—", None, None, "", "UNKNOWN", "limit name not known; check spelling"
                )
            )
            continue
        section_name, spec = known[key]
        limit = as_float(raw_limit)
        holders = [run for run in runs if section_name in run.results]
        if not holders:
            if _expected(section_name, runs):
                verdict, note = "MISSING", f"no {section_name} results in this run"
            else:
                verdict, note = "N/A", _not_applicable(section_name, runs)
            checks.append(Check(key, key, "—", limit, None, spec.unit, verdict, note))
            continue
        for run in holders:
            section = run.results[section_name]
            if not isinstance(section, dict) or "error" in section:
                error = section.get("error") if isinstance(section, dict) else "not an object"
                note = f"{section_name} analysis failed: {error_text(error)}"
                checks.append(
                    Check(key, section_name, run.title, limit, None, spec.unit, "MISSING", note)
                )
                continue
            for name, value, note in spec.extract(section):
                if value is not None and math.isnan(value):
                    verdict, value = "N/A", None
                elif limit is None:
                    verdict, note = "INVALID", f"limit {raw_limit!r} is not a number"
                else:
                    verdict = _verdict(limit, value)
                checks.append(Check(key, name, run.title, limit, value, spec.unit, verdict, note))
    return checks


def _not_applicable(section: str, runs: list[RunData]) -> str:
    """Why a limit on `section` is not applied: none of these runs' procedures makes it."""
    procedures = list(dict.fromkeys(run.procedure for run in runs if run.procedure))
    made_by = " + ".join(procedures) or "these"
    return f"not measured here: {made_by} runs make no {section} results (its own run checks it)"


def _expected(section: str, runs: list[RunData]) -> bool:
    """Whether the procedure(s) of these runs should have produced `section`.

    A "full" run, or a run whose procedure is not recorded, is expected to produce everything.
    """
    return any(run.procedure in (section, "full", "") for run in runs)


def overall_verdict(checks: list[Check], runs: list[RunData]) -> tuple[str, list[str]]:
    """``PASS | FAIL | INCOMPLETE`` and the reasons behind it (one line each)."""
    reasons: list[str] = []
    failed = [c for c in checks if c.verdict == "FAIL"]
    for check in failed:
        reasons.append(
            f"{check.name} = {check.value:.6g} {check.unit} "
            f"exceeds limit {check.limit:g} {check.unit}"
        )
    for run in runs:
        if run.status.status != "success":
            text = f"run {run.title}: {run.status.status}"
            reasons.append(f"{text} ({run.status.message})" if run.status.message else text)
        for name, section in run.results.items():
            if isinstance(section, dict) and "error" in section:
                error = error_text(section["error"])
                reasons.append(f"run {run.title}: {name} analysis failed: {error}")
    for check in checks:
        if (
            check.verdict in ("MISSING", "INVALID", "UNKNOWN")
            and "analysis failed" not in check.note
        ):
            reasons.append(f"limit {check.key}: {check.verdict.lower()} ({check.note})")
    if failed:
        return "FAIL", reasons
    if not checks:
        reasons.append("no [acceptance] limits in the config: nothing to sign off against")
    elif not any(c.verdict == "PASS" for c in checks):
        reasons.append("none of the acceptance limits could be checked on this run's results")
    return ("INCOMPLETE", reasons) if reasons else ("PASS", reasons)


@dataclass(frozen=True)
class SignOff:
    """Who, what and when, for the signature block. Empty strings are shown as "—"."""

    operator: str
    sensor_serial: str
    run_date: str
    config_hash: str
    software_version: str
    report_date: str


def _first(runs: list[RunData], get: Callable[[RunData], Any]) -> str:
    for run in runs:
        value = get(run)
        if value not in (None, ""):
            return str(value)
    return ""


def _table(run: RunData, section: str) -> dict[str, Any]:
    table = run.config.get(section)
    return table if isinstance(table, dict) else {}


def _software(run: RunData) -> Any:
    software = run.meta.get("software")
    return software.get("station") if isinstance(software, dict) else None


def _readable_time(iso: str) -> str:
    """``2026-12-21T23:41:55.93Z`` -> ``2026-12-21 23:41:55 UTC``; other text as it is."""
    if "T" not in iso:
        return iso
    return iso.replace("T", " ").split(".")[0].rstrip("Z") + " UTC"


def sign_off(runs: list[RunData]) -> SignOff:
    """Sign-off fields, from run.json first and the config second."""
    return SignOff(
        operator=_first(runs, lambda r: r.meta.get("operator"))
        or _first(runs, lambda r: _table(r, "station").get("operator")),
        sensor_serial=_first(runs, lambda r: r.meta.get("sensor_serial"))
        or _first(runs, lambda r: _table(r, "sensor").get("serial_number")),
        run_date=_readable_time(
            _first(runs, lambda r: r.meta.get("created") or r.meta.get("created_utc"))
        ),
        config_hash=_first(runs, lambda r: r.meta.get("config_hash")),
        software_version=_first(runs, _software),
        report_date=datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
    )
