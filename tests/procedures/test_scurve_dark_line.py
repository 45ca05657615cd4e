"""The random error's budget line for the run's own dark (`procedures/scurve/dark.py`): the
residual the mean dark leaves in every frame, and the random error's spread when the scan is
centroided again with fresh draws of it (docs/study.md, "The dark's own noise")."""

import json
from types import SimpleNamespace

import numpy as np

from procedures.scurve.dark import DARK_REPEATS, DarkResidual
from procedures.scurve.results import ScurveResults


def _dark(frames):
    return SimpleNamespace(frames=frames, roi=SimpleNamespace(col0=10, row0=20))


def test_the_residual_is_the_dark_frames_scatter_over_their_root_number():
    sigma_adu, n_frames = 2.5, 16
    frames = np.random.default_rng(3).normal(100.0, sigma_adu, (n_frames, 64, 64))
    residual = DarkResidual.of(_dark(frames))
    # the pooled per-pixel variance has 64 * 64 * 15 degrees of freedom: its sd is 0.3 %
    assert abs(residual.sd_adu / (sigma_adu / np.sqrt(n_frames)) - 1.0) < 4 * 0.003
    assert (residual.col0, residual.row0, residual.shape) == (10, 20, (64, 64))
    assert DarkResidual.of(_dark(frames[:1])) is None  # one frame: no scatter to draw from
    assert DarkResidual.of(_dark(np.full((4, 8, 8), 100.0))) is None  # a noise-free dark


def test_gauss_feels_the_dark_and_the_budget_says_so(sim_run):
    run_dir = sim_run("sim-cao2019", "scurve", "phase-tiny", algorithms=["gauss", "cog"])
    res = ScurveResults.from_json(json.loads((run_dir / "results.json").read_text())["scurve"])
    for name in ("gauss", "cog"):
        row = res.algorithms[name]
        assert row.random_dark_repeats == DARK_REPEATS
        assert 0 < row.random_dark_sd_x_px < row.random_x_px
        line = {c["name"]: c for c in res.budgets(name)["random_x_px"]["contributions"]}
        dark_line = line["the dark frames' noise"]
        assert dark_line["standard_uncertainty"] == row.random_dark_sd_x_px
        assert dark_line["dof"] == DARK_REPEATS - 1
    # the free-width fit near pixel edges is fragile; the centre of gravity is linear in the
    # pixels, so a dark pattern common to a position's frames leaves its scatter almost alone
    gauss, cog = res.algorithms["gauss"], res.algorithms["cog"]
    assert gauss.random_dark_sd_x_px > 3 * cog.random_dark_sd_x_px
