"""Report of a Monte-Carlo study: bias, spread and coverage of every scored quantity, with
histograms of the normalised errors. Input is the study summary (`station.app.study`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from station.files import atomic_write_text, dumps
from station.report.html import Image, Note, Section, Table, render_document
from station.report.plots import to_png


def z_histogram(name: str, z: np.ndarray) -> Figure:
    """Histogram of error / stated sigma over the trials, with the standard normal density."""
    fig = Figure(figsize=(5.0, 3.4))
    ax = fig.add_subplot()
    z = z[np.isfinite(z)]
    if z.size:
        edges = np.linspace(min(-4.0, z.min()), max(4.0, z.max()), 31)
        ax.hist(z, bins=edges, density=True, color="#7aa6d6", edgecolor="#2f5d8a")
        grid = np.linspace(edges[0], edges[-1], 200)
        ax.plot(grid, stats.norm.pdf(grid), color="#cf222e", label="N(0, 1)")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("error / stated sigma")
    ax.set_ylabel("density")
    ax.set_title(f"{name}: {z.size} trials")
    fig.tight_layout()
    return fig


def _pct(value: float) -> str:
    return f"{100 * value:.1f} %" if np.isfinite(value) else "—"


def _ci(pair: list[float]) -> str:
    return f"[{_pct(pair[0])}, {_pct(pair[1])}]"


def write_study_report(study_dir: Path, summary: dict[str, Any], z_values: dict[str, np.ndarray]):
    """Write ``report/index.html`` and one PNG per quantity; returns the page path."""
    out = Path(study_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    header = summary["study"]
    overview = Table(
        ["item", "value"],
        [
            ["procedure", header["procedure"]],
            ["trials asked", header["trials"]],
            ["trials done", summary["trials_done"]],
            ["trials failed", summary["trials_failed"]],
            ["base seed", header["base_seed"]],
            ["simulated stage errors / stated [stage]", header.get("stage_error_factor", 1.0)],
            ["parameters", ", ".join(f"{k}={v}" for k, v in header["params"].items()) or "—"],
            ["median trial time (s)", summary["median_trial_s"]],
        ],
    )
    rows = []
    for c in summary["coverage"]:
        rows.append(
            [
                c["name"],
                c["unit"],
                c.get("truth", "run"),
                c["trials"],
                c["bias"],
                c["spread"],
                c["mean_sigma"],
                c["z_rms"],
                f"{_pct(c['within_1_sigma'])} {_ci(c['within_1_sigma_ci95'])}",
                f"{_pct(c['within_U'])} {_ci(c['within_U_ci95'])}",
            ]
        )
    coverage = Table(
        [
            "quantity",
            "unit",
            "truth",
            "trials",
            "bias",
            "spread (1 sd)",
            "mean stated sigma",
            "RMS error/sigma",
            "within 1 sigma (nominal 68.3 %) [95 % CI]",
            "within U, k = 2 (nominal 95.4 %) [95 % CI]",
        ],
        rows,
        "error = estimate - truth: the truth the run records (run) or, where the run holds none, "
        "the mean over the study's trials (study mean); a stated sigma is honest when the "
        "coverage matches the nominal probability within its binomial confidence interval",
    )
    region_rows = [
        [r["name"], r["trials"], _pct(r["nominal"]), f"{_pct(r['within'])} {_ci(r['ci95'])}"]
        for r in summary["regions"]
    ]
    blocks: list[Any] = [coverage]
    if region_rows:
        blocks.append(
            Table(
                ["2-D region", "trials", "nominal", "within [95 % CI]"],
                region_rows,
                "stated uncertainty ellipse (independent coordinates) of the given probability",
            )
        )
    for verdict in summary["verdicts"]:
        blocks.append(Note(verdict["text"], "info" if verdict["ok"] else "warn"))
    flag_rows = [
        [f["check"], f["trials"], f["flagged"], f"{_pct(f['rate'])} {_ci(f['rate_ci95'])}"]
        for f in summary.get("flags", [])
    ]
    if flag_rows:
        blocks.append(
            Table(
                ["the run's own check", "trials", "flagged", "flag rate [95 % CI]"],
                flag_rows,
                "how often each trial's own consistency check flagged it (e.g. stage_consistent: "
                "the phase scan's visit scatter against the stated stage accuracy and the noise)",
            )
        )
    figures = []
    for name, z in z_values.items():
        png = to_png(z_histogram(name, z))
        file_name = f"z_{name}.png"
        (out / file_name).write_bytes(png)
        figures.append(Image(png, f"{name}: error / stated sigma", file_name))
    failures = [
        Note(f"trial {t['trial']}: {t['error']['type']}: {t['error']['message']}", "error")
        for t in summary["failed"]
    ]
    sections = [
        Section("Study", [overview], "study"),
        Section("Coverage of the stated uncertainties", blocks, "coverage"),
        Section("Normalised errors", figures, "histograms"),
    ]
    if failures:
        sections.append(Section("Failed trials", failures, "failed"))
    page = out / "index.html"
    atomic_write_text(page, render_document(f"Study: {header['procedure']}", sections))
    atomic_write_text(out / "summary.json", dumps(summary, indent=2))
    return page
