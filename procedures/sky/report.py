"""The sky check's report section: the three lines side by side, the verdict in words
(does the lab calibration beat the sky's own?), a radial trend named when present, and the
figures: residual vector field over the frame, residual against magnitude and field radius,
histogram of per-star residuals."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from station.report import sections
from station.report.html import Note, Section, Table

LINE_LABELS = {
    "calibrated": "calibrated (this station)",
    "classic": "classic (pinhole, nominal f, array centre)",
    "self_calibrated": "self-calibrated (tetra3rs, even frames)",
}


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if np.isfinite(value) else None


def _get(table: Any, *keys: str) -> Any:
    for key in keys:
        table = table.get(key) if isinstance(table, dict) else None
    return table


def verdict_text(raw: dict[str, Any]) -> tuple[str, str]:
    """(sentence, note kind): whether the lab calibration beats the sky's own."""
    own = _num(_get(raw, "residual_rms_arcsec", "calibrated"))
    sky = _num(_get(raw, "residual_rms_arcsec", "self_calibrated"))
    if own is None or sky is None:
        return (
            "The lab calibration could not be compared with the sky's own self-calibration "
            "(too few identified frames on one of the halves).",
            "warn",
        )
    if own <= sky:
        return (
            f"The lab calibration beats the sky's own: {own:.3g} arcsec residual RMS on the "
            f"held-out frames against {sky:.3g} arcsec for tetra3rs's self-calibration.",
            "info",
        )
    return (
        f"The lab calibration does NOT beat the sky's own: {own:.3g} arcsec residual RMS on "
        f"the held-out frames against {sky:.3g} arcsec for tetra3rs's self-calibration.",
        "warn",
    )


def _lines_table(raw: dict[str, Any]) -> Table:
    rows = []
    for line, label in LINE_LABELS.items():
        j = _get(raw, "eq14_j", line) or {}
        rows.append(
            [
                label,
                _get(raw, "residual_rms_arcsec", line),
                _get(raw, "eq13_rad", line),
                j.get("signed") if isinstance(j, dict) else None,
                j.get("absolute") if isinstance(j, dict) else None,
            ]
        )
    truth = raw.get("truth") if isinstance(raw.get("truth"), dict) else None
    headers = ["line", "residual RMS [arcsec]", "eq. 13 [rad]", "eq. 14 J signed", "J absolute"]
    if truth:
        headers.append("residual vs true attitude [arcsec]")
        for row, line in zip(rows, LINE_LABELS, strict=True):
            row.append(_get(truth, "residual_rms_arcsec", line))
        rows.append(["true lens (floor: centroid error alone)", None, None, None, None,
                     _get(truth, "residual_rms_arcsec", "true_lens")])  # fmt: skip
    caption = f"the three lines on the same held-out frames ({_get(raw, 'scoring', 'held_out')})"
    return Table(headers, rows, caption)


def _summary_table(raw: dict[str, Any]) -> Table:
    sigma = _get(raw, "attitude_sigma_arcsec", "calibrated") or {}
    stated = raw.get("stated_direction_sigma_arcsec") or {}
    places = raw.get("places") or {}
    self_cal = _get(raw, "scoring", "self_calibration") or {}
    export = raw.get("camera_export") or {}
    rows = [
        ["images", raw.get("images")],
        ["identified", raw.get("identified")],
        ["skipped", len(raw.get("skipped") or [])],
        ["saturated stars (left out of the fits)", raw.get("saturated_stars")],
        ["attitude sigma, cross-boresight per axis [arcsec]", sigma.get("cross_boresight_arcsec")],
        ["attitude sigma, roll [arcsec]", sigma.get("roll_arcsec")],
        [
            "stated direction sigma, median / max [arcsec]",
            [stated.get("median"), stated.get("max")],
        ],
        ["combined sigma (centroid + map), median [arcsec]", stated.get("combined_median")],
        ["coverage within 1 sigma", raw.get("coverage_within_1_sigma")],
        ["self-calibration model", self_cal.get("model") or self_cal.get("unavailable")],
        ["aberration", places.get("aberration")],
        ["refraction", places.get("refraction")],
        ["tetra3rs export", f"{_get(export, 'distortion', 'model')} ({export.get('source')})"],
    ]
    return Table(["quantity", "value"], rows, "sky check")


def _star_figures(content, section: Section, prefix: str, stars: dict, width: int, height: int):
    xy = np.asarray(stars["xy_px"], float)
    res = np.asarray(stars["residual_calibrated_arcsec"], float)
    mag = np.asarray(stars["mag"], float)
    norm = np.hypot(res[:, 0], res[:, 1])
    fig = Figure(figsize=(6.4, 5.6))
    ax = fig.add_subplot()
    scale = float(np.nanpercentile(norm, 90)) or 1.0
    ax.quiver(xy[:, 0], xy[:, 1], res[:, 0], res[:, 1], angles="xy", scale_units="xy",
              scale=scale / (0.05 * max(width, height)), width=0.003)  # fmt: skip
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("x [px]")
    ax.set_ylabel("y [px]")
    ax.set_title(f"calibrated residuals (arrow of {scale:.2g} arcsec = 5 % of the frame)")
    sections.add_figure(
        content, section, f"{prefix}sky_residual_field", fig, "residual vector field"
    )

    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    radius = np.linalg.norm(xy - centre, axis=1)
    fig = Figure(figsize=(9.6, 3.8))
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    ax1.plot(mag, norm, ".", ms=3)
    ax1.set_xlabel("G magnitude")
    ax1.set_ylabel("residual [arcsec]")
    ax2.plot(radius, norm, ".", ms=3)
    ax2.set_xlabel("field radius [px]")
    ax2.set_ylabel("residual [arcsec]")
    fig.tight_layout()
    sections.add_figure(content, section, f"{prefix}sky_residual_mag_radius", fig,
            "calibrated residual against magnitude and field radius")  # fmt: skip

    fig = Figure(figsize=(6.4, 3.8))
    ax = fig.add_subplot()
    held = np.asarray(stars["held_out"], bool)
    for line in LINE_LABELS:
        r = np.asarray(stars[f"residual_{line}_arcsec"], float)[held]
        r = np.hypot(r[:, 0], r[:, 1])
        r = r[np.isfinite(r)]
        if r.size:
            ax.hist(r, bins=30, histtype="step", label=LINE_LABELS[line])
    ax.set_xlabel("per-star residual [arcsec] (held-out frames)")
    ax.set_ylabel("stars")
    ax.legend(fontsize=7)
    sections.add_figure(content, section, f"{prefix}sky_residual_histogram", fig,
            "histogram of per-star residuals, the three lines")  # fmt: skip


def sky_section(run, prefix: str, content) -> None:
    """Add the sky check's section (a `station.report` section builder)."""
    title, anchor = f"Sky check — {run.title}", f"{prefix}sky"
    raw = run.results.get("sky")
    if not isinstance(raw, dict) or "error" in raw:
        error = raw.get("error") if isinstance(raw, dict) else "no sky results"
        text = error.get("message") if isinstance(error, dict) else str(error)
        content.sections.append(Section(title, [Note(f"analysis failed: {text}", "error")], anchor))
        return
    sentence, kind = verdict_text(raw)
    section = Section(title, [Note(sentence, kind), _lines_table(raw), _summary_table(raw)], anchor)
    trend = raw.get("radial_trend") or {}
    if trend.get("significant"):
        section.blocks.append(
            Note(
                f"Radial trend in the calibrated residuals: "
                f"{trend['slope_arcsec_per_kpx']:.3g} +- {trend['slope_sigma_arcsec_per_kpx']:.2g}"
                f" arcsec per 1000 px of field radius (plate scale off by "
                f"{trend['plate_scale_error_relative']:.2e}): focal length / temperature.",
                "warn",
            )
        )
    skipped = raw.get("skipped") or []
    if skipped:
        rows = [[s.get("file"), s.get("reason")] for s in skipped]
        section.blocks.append(Table(["frame", "why skipped"], rows, "frames left out"))
    stars = run.arrays.get("sky_stars")
    export = raw.get("camera_export") or {}
    width, height = export.get("image_width"), export.get("image_height")
    if stars and "xy_px" in stars and len(stars["xy_px"]) and width and height:
        _star_figures(content, section, prefix, stars, int(width), int(height))
    else:
        section.blocks.append(Note("no scored stars to plot (results/sky_stars.npz)", "warn"))
    content.sections.append(section)
