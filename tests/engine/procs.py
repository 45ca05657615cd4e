"""Test procedures for the engine: an adaptive scan and variants that misbehave."""

from __future__ import annotations

from typing import Any

import numpy as np

from procedures.base import Param, Procedure
from procedures.steps import Acquire
from station.devices import Roi
from station.errors import AnalysisError

WINDOW_PX = 12


def _peak_px(record) -> tuple[float, float]:
    """Sensor (x, y) of the brightest pixel of the mean frame."""
    row, col = np.unravel_index(np.argmax(record.mean_frame()), record.frames.shape[1:])
    return record.roi.col0 + float(col), record.roi.row0 + float(row)


def _centroid_px(record, dark: np.ndarray) -> tuple[float, float]:
    image = np.clip(record.mean_frame() - dark, 0.0, None)
    rows, cols = np.indices(image.shape)
    total = image.sum()
    return (
        record.roi.col0 + float((cols * image).sum() / total),
        record.roi.row0 + float((rows * image).sum() / total),
    )


class ScanProcedure(Procedure):
    """Locate the spot on a full frame, read a window around it, take a dark, scan along X."""

    name = "fake-scan"
    title = "Fake scan"

    n_points = Param(6, minimum=1, maximum=50, unit="points", help="scan positions")
    frames = Param(3, minimum=1, maximum=20, unit="frames", help="frames per position")
    spacing_mm = Param(0.05, minimum=0.0, maximum=0.5, unit="mm", help="X step")
    x_start_mm = Param(-0.1, minimum=-5.0, maximum=5.0, unit="mm", help="first X")

    def plan(self, bench):
        home = {"X": 0.0, "Y": 0.0}
        located = yield Acquire("locate", pose=home, frames=1, meta={"role": "locate"})
        if located is None:  # dry run: assume the spot at the sensor centre
            x_px, y_px = (bench.camera.width_px - 1) / 2, (bench.camera.height_px - 1) / 2
        else:
            x_px, y_px = _peak_px(located)
        roi = Roi(
            int(round(x_px)) - WINDOW_PX // 2,
            int(round(y_px)) - WINDOW_PX // 2,
            WINDOW_PX,
            WINDOW_PX,
        )
        yield Acquire(
            "dark",
            pose=None,
            frames=self.frames,
            shutter_open=False,
            roi=roi,
            meta={"role": "dark"},
        )
        for k in range(self.n_points):
            x_mm = self.x_start_mm + k * self.spacing_mm
            yield Acquire(
                f"scan {k}",
                pose={"X": x_mm, "Y": 0.0},
                frames=self.frames,
                roi=roi,
                intensity=0.8,
                exposure_ms=20.0,
                meta={"role": "scan", "k": k, "x_mm": x_mm},
            )

    def analyze(self, run) -> dict[str, Any]:
        steps = list(run.steps())
        dark = next(s for s in steps if s.meta["role"] == "dark").mean_frame()
        scan = [s for s in steps if s.meta["role"] == "scan"]
        if not scan:
            raise AnalysisError("no scan steps stored")
        centroids = np.array([_centroid_px(s, dark) for s in scan])
        x_mm = np.array([s.meta["x_mm"] for s in scan])
        slope_px_per_mm = float(np.polyfit(x_mm, centroids[:, 0], 1)[0]) if len(scan) > 1 else 0.0
        run.save_array("centroids", x_mm=x_mm, centroids_px=centroids)
        return {
            "centroids_px": centroids.tolist(),
            "slope_px_per_mm": slope_px_per_mm,
            "n_scan": len(scan),
            "sum_adu": int(sum(int(s.frames.sum()) for s in steps)),
        }


class BrokenAnalysis(ScanProcedure):
    name = "fake-broken-analysis"

    def analyze(self, run) -> dict[str, Any]:
        raise AnalysisError("deliberately broken analysis")


class OtherScan(ScanProcedure):
    """Same name and params as ScanProcedure, but a different plan (a changed procedure)."""

    def plan(self, bench):
        for k in range(self.n_points + 2):
            yield Acquire(f"other {k}", pose={"X": 0.01 * k}, frames=self.frames)
