"""`write_report`: a run directory -> index.html, summary.json, PNG plots and 3-D renders."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from station.errors import RunFileError
from station.report import render3d
from station.report.html import Image, Note, Page, Section, Table, render_page
from station.report.rundata import ReportedProcedure, RunData, inside, load_runs
from station.report.sections import (
    finite_or_none,
    key_figures,
    run_content,
    safe_stem,
    truth_blocks,
)
from station.report.signoff import acceptance_limits, evaluate, overall_verdict, sign_off
from station.report.summary import find_sky_checks, headline, summary_blocks
from station.runfile import HEADER_FILE

HTML_FILE = "index.html"
SUMMARY_FILE = "summary.json"
DEFAULT_OUT = "report"
TRUTH_STEM = "sim_truth"
DEVICES_DIR = "devices"
TRANSCRIPT_BYTES = 8192
TRANSCRIPT_LINES = 40
# the key packages whose installed versions the software appendix lists
SOFTWARE_PACKAGES = (
    "star-calibration-station", "numpy", "scipy", "opencv-contrib-python-headless", "pymodbus",
    "pyserial", "pydantic", "matplotlib", "pyvista", "h5py", "astropy", "dask", "click", "rich",
)  # fmt: skip


@dataclass(frozen=True)
class ReportPaths:
    """Where a report went. `renders_missing` maps a render name to why it is missing."""

    out_dir: Path
    html: Path
    summary: Path
    verdict: str
    plots: dict[str, Path] = field(default_factory=dict)
    renders: dict[str, Path] = field(default_factory=dict)
    renders_missing: dict[str, str] = field(default_factory=dict)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _refuse_invalid_headers(runs: list[RunData]) -> None:
    """A run whose run.json cannot be read gets no report (a certificate of unknown origin)."""
    for run in runs:
        bad = [p for p in run.problems if p.startswith(f"{HEADER_FILE}:")]
        if bad or ((run.run_dir / HEADER_FILE).exists() and not run.meta):
            reason = bad[0] if bad else f"{HEADER_FILE}: empty"
            raise RunFileError(
                f"{run.run_dir}: {reason}; no report written: run `station verify "
                f"{run.run_dir}` and restore run.json from the run's export or a backup"
            )


def _out_file(out_dir: Path, name: str) -> Path:
    path = out_dir / name
    if not inside(out_dir, path):
        raise RunFileError(f"{name}: report file would land outside {out_dir}; report it as a bug")
    return path


def _do_renders(surfaces: dict, out_dir: Path, enabled: bool) -> dict[str, tuple[Path | None, str]]:
    if not surfaces:
        return {}
    if not enabled:
        reason = "3-D renders were switched off for this report (renders=False)"
        return {name: (None, reason) for name in surfaces}
    works, reason = render3d.probe()
    if not works:
        return {name: (None, reason) for name in surfaces}
    return render3d.render_surfaces(surfaces, out_dir)


def _problems_section(runs: list[RunData]) -> Section | None:
    rows = [[run.title, problem] for run in runs for problem in run.problems]
    if not rows:
        return None
    table = Table(["run", "problem"], rows, "files that could not be read as expected")
    return Section("Run file problems", [table], "problems")


def _status_section(runs: list[RunData]) -> Section:
    rows = [
        [
            r.title,
            r.procedure,
            r.status.status,
            _duration(r.status.modelled_s),
            _duration(r.status.wall_elapsed_s),
            r.status.message,
        ]
        for r in runs
    ]
    table = Table(
        ["run", "procedure", "status", "modelled lab time", "wall time", "message"],
        rows,
        "modelled lab time: the plan's duration on the lab bench (moves at the configured "
        "velocities, settling, exposures), the same on a simulated and a real bench",
    )
    return Section("Run status and duration", [table], "status")


def _software_section(runs: list[RunData]) -> Section:
    """Versions each run recorded, and those installed where this report was written."""
    blocks: list = []
    rows = []
    for run in runs:
        software = run.meta.get("software")
        if isinstance(software, dict):
            rows += [[run.title, str(k), v] for k, v in software.items()]
    if rows:
        blocks.append(Table(["run", "package", "version"], rows, "software recorded by the run"))
    installed = [["python", sys.version.split()[0]]]
    for name in SOFTWARE_PACKAGES:
        try:
            installed.append([name, metadata.version(name)])
        except metadata.PackageNotFoundError:
            installed.append([name, "not installed"])
    caption = "installed where this report was written (importlib.metadata)"
    blocks.append(Table(["package", "version"], installed, caption))
    return Section("Software versions", blocks, "software")


def _flatten(table: dict[str, Any], prefix: str = "") -> list[list[Any]]:
    rows = []
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            rows += _flatten(value, f"{name}.")
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for i, item in enumerate(value):
                rows += _flatten(item, f"{name}[{i}].")
        else:
            rows.append([name, value])
    return rows


def _config_section(runs: list[RunData]) -> Section | None:
    """The bench config of the first run that has one ([sim.*]: the simulator's, in the
    simulated-bench appendix as truth, not here)."""
    config = next((r.config for r in runs if r.config), {})
    if not config:
        return None
    shown = {k: v for k, v in config.items() if k != "sim"}
    blocks: list = [Table(["key", "value"], _flatten(shown), "config.toml (resolved)")]
    if "sim" in config:
        blocks.append(Note("[sim] tables: the simulator's settings (not shown: its truth is in "
                           "the simulated-bench appendix)"))  # fmt: skip
    return Section("Configuration", blocks, "config")


def _transcripts_section(runs: list[RunData]) -> Section | None:
    """The first lines of each device's byte log (devices/*.log), folded away."""
    blocks: list = []
    for run in runs:
        folder = run.run_dir / DEVICES_DIR
        if not folder.is_dir() or not inside(run.run_dir, folder):
            continue
        for path in sorted(folder.glob("*.log")):
            if not path.is_file() or not inside(run.run_dir, path):
                continue
            try:
                with path.open("rb") as handle:
                    head = handle.read(TRANSCRIPT_BYTES)
                size = path.stat().st_size
            except OSError as exc:
                blocks.append(Note(f"{run.title}/{DEVICES_DIR}/{path.name}: unreadable ({exc})"))
                continue
            lines = head.decode("utf-8", errors="replace").splitlines()[:TRANSCRIPT_LINES]
            text = f"{run.title}: {DEVICES_DIR}/{path.name} ({size} bytes; first lines below)"
            blocks.append(Note(text, "info", "\n".join(lines)))
    return Section("Device transcripts", blocks, "transcripts") if blocks else None


def _truth_section(
    runs: list[RunData], scored: list, out: Path
) -> tuple[Section | None, Path | None]:
    """The simulator's truth, once: the distinct truths the runs recorded as tables of named
    quantities (arrays saved to ``sim_truth.npz``), then the figures scored against it."""
    distinct: dict[str, list[RunData]] = {}
    for run in runs:
        truth = run.meta.get("truth")
        if isinstance(truth, dict) and truth:
            key = json.dumps(finite_or_none(truth), sort_keys=True, default=str)
            distinct.setdefault(key, []).append(run)
    blocks: list = []
    arrays: dict[str, Any] = {}
    for i, holders in enumerate(distinct.values()):
        names = ", ".join(r.title for r in holders)
        tag = "" if len(distinct) == 1 else f"truth{i + 1}."
        tables, found = truth_blocks(holders[0].meta["truth"], TRUTH_STEM)
        blocks.append(Note(f"recorded by the simulated bench in run.json (runs: {names})"))
        blocks += tables
        arrays.update({f"{tag}{name}": value for name, value in found.items()})
    blocks += scored
    if not blocks:
        return None, None
    npz_path = None
    if arrays:
        npz_path = _out_file(out, f"{TRUTH_STEM}.npz")
        tmp = npz_path.with_name(npz_path.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, npz_path)
    title = "Simulated bench: the simulator's truth and the figures scored against it"
    return Section(title, blocks, "truth"), npz_path


def _duration(seconds: float | None) -> str:
    """h:mm:ss, or "—" when the run did not record it."""
    if seconds is None:
        return "—"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}"


def write_report(
    run_dir: Path | str,
    out_dir: Path | str | None = None,
    *,
    procedures: Sequence[ReportedProcedure],
    renders: bool = True,
):
    """Write the report of `run_dir` (a run, or a parent holding sub-runs) into `out_dir`.

    `procedures` are the procedure classes the report knows (the application passes its
    registry, plus an operator's procedure): their sections, arrays and acceptance limits.
    `out_dir` defaults to ``RUN/report``. Returns `ReportPaths`. Raises `RunFileError` when
    `run_dir` holds no run at all; anything less (missing sections, unreadable files, a failing
    3-D renderer) is reported in the page instead.
    """
    root = Path(run_dir)
    runs = load_runs(root, procedures)
    _refuse_invalid_headers(runs)
    out = Path(out_dir) if out_dir is not None else root / DEFAULT_OUT
    out.mkdir(parents=True, exist_ok=True)

    limits = acceptance_limits(runs)
    checks = evaluate(limits, runs, procedures)
    verdict, reasons = overall_verdict(checks, runs)

    sections: list[Section] = []
    figures: dict[str, bytes] = {}
    surfaces: dict = {}
    slots: dict[str, Section] = {}
    appendix_lists: list[list[Section]] = []
    truth_blocks_scored: list = []
    used_prefixes: set[str] = set()
    for run in runs:
        prefix = ""
        if len(runs) > 1:
            prefix = safe_stem(run.label if run.label != "." else "main")
            while prefix in used_prefixes:
                prefix += "_"
            used_prefixes.add(prefix)
            prefix += "_"
        content = run_content(run, prefix, procedures)
        sections += content.sections
        appendix_lists.append(content.appendices)
        truth_blocks_scored += content.truth
        figures.update(content.figures)
        surfaces.update(content.surfaces)
        slots.update(content.render_slots)

    plot_paths = {}
    for name, png in figures.items():
        path = _out_file(out, f"{name}.png")
        path.write_bytes(png)
        plot_paths[name] = path

    render_paths: dict[str, Path] = {}
    missing: dict[str, str] = {}
    for name, (path, reason) in _do_renders(surfaces, out, renders).items():
        section = slots[name]
        title = surfaces[name].title
        if path is not None:
            render_paths[name] = path
            section.blocks.append(Image(path.read_bytes(), f"3-D render: {title}", path.name))
        else:
            missing[name] = reason
            section.blocks.append(Note(f"3-D render missing ({title}): {reason}", "warn"))

    appendices = [a for run_appendices in appendix_lists for a in run_appendices]
    appendices.append(_status_section(runs))
    problems = _problems_section(runs)
    if problems:
        appendices.append(problems)
    for extra in (_config_section(runs), _software_section(runs), _transcripts_section(runs)):
        if extra is not None:
            appendices.append(extra)
    truth_section, truth_npz = _truth_section(runs, truth_blocks_scored, out)
    if truth_section is not None:
        appendices.append(truth_section)

    signoff = sign_off(runs)
    main = runs[0]
    subject = root.resolve().name if len(runs) > 1 else main.title
    sky = find_sky_checks(runs, procedures)
    page = Page(
        title=f"Calibration certificate — {subject}",
        verdict=verdict,
        reasons=reasons,
        headline=headline(runs, checks),
        summary=summary_blocks(runs, checks, sky, procedures),
        sections=sections,
        appendices=appendices,
        signoff_rows=[
            ("operator", signoff.operator),
            ("sensor serial number", signoff.sensor_serial),
            ("run date", signoff.run_date),
            ("config hash", signoff.config_hash),
            ("station software version", signoff.software_version),
            ("report generated", signoff.report_date),
        ],
        signoff_verdict=verdict,
    )
    html_path = _out_file(out, HTML_FILE)
    _write_atomic(html_path, render_page(page))

    summary = {
        "verdict": verdict,
        "reasons": reasons,
        "run_dir": str(root),
        "runs": [
            {
                "label": r.label,
                "run_id": r.meta.get("run_id"),
                "procedure": r.procedure,
                "status": r.status.status,
                "message": r.status.message,
                "problems": r.problems,
                "key_figures": key_figures(r),
            }
            for r in runs
        ],
        "checks": [c.as_dict() for c in checks],
        "signoff": vars(signoff),
        "plots": {name: path.name for name, path in plot_paths.items()},
        "renders": {name: path.name for name, path in render_paths.items()},
        "renders_missing": missing,
        "sky_checks": [vars(check) for check in sky],
        "simulator_truth_arrays": truth_npz.name if truth_npz else None,
        "python": sys.version.split()[0],
    }
    summary_path = _out_file(out, SUMMARY_FILE)
    _write_atomic(summary_path, json.dumps(finite_or_none(summary), indent=2, allow_nan=False))
    return ReportPaths(out, html_path, summary_path, verdict, plot_paths, render_paths, missing)
