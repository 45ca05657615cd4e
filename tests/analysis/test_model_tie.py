"""Model choice (issue 22): among the candidates tied with the best hold-out (within
EQUALLY_GOOD_SIGMAS of its standard error), the one with the fewest parameters is chosen; a radial
extension that ties replaces it, a residual spline only if it beats it beyond a tie."""

from __future__ import annotations

import numpy as np

from station.analysis.camera_selection import (
    EQUALLY_GOOD_SIGMAS,
    ModelScore,
    _simplest_of_the_tie,
    select_model,
)
from tests.analysis.test_targets_he import HE_TRUTH, SENSOR, control_points, noisy

N_VALUES = 2 * 441  # a 21 x 21 grid, x and y


def _score(label, name, n_params, heldout_px, **options):
    return ModelScore(label, name, options, n_params, heldout_px, heldout_px, n_values=N_VALUES)


def test_the_he_bench_tie_goes_to_brown():
    """The demo's He bench: partition beat brown by 0.000012 px, ~0.04 of a standard error."""
    scores = [
        _score("pinhole", "pinhole", 6, 0.29),
        _score("brown", "brown", 12, 0.008225),
        _score("polynomial3", "polynomial", 20, 0.008290, order=3),
        _score("partition", "partition", 18, 0.008213),
        _score("zernike", "zernike", 48, 0.0093),
    ]
    chosen, record = _simplest_of_the_tie(scores)
    assert chosen.label == "brown"
    assert record["lowest_holdout"] == "partition"
    sigma = 0.008213 / np.sqrt(2 * N_VALUES)
    assert record["tie_limit_px"] == 0.008213 + EQUALLY_GOOD_SIGMAS * sigma
    assert record["tied"] == ["partition", "brown", "polynomial3"]  # lowest hold-out first
    assert "zernike" not in record["tied"] and "pinhole" not in record["tied"]


def test_a_clear_win_is_not_a_tie():
    sigma = 0.008 / np.sqrt(2 * N_VALUES)
    scores = [
        _score("brown", "brown", 12, 0.008 + 2.5 * EQUALLY_GOOD_SIGMAS * sigma),
        _score("partition", "partition", 18, 0.008),
    ]
    chosen, record = _simplest_of_the_tie(scores)
    assert chosen.label == "partition" and record["tied"] == ["partition"]


def test_equal_parameter_counts_go_to_the_lower_holdout():
    scores = [
        _score("brown", "brown", 12, 0.0101),
        _score("partition", "partition", 12, 0.0100),  # one region: brown's parameters
    ]
    assert _simplest_of_the_tie(scores)[0].label == "partition"


def test_select_model_on_a_brown_lens_records_the_tie():
    s_nom, pixels, _ = control_points(HE_TRUTH, grid=11)
    candidates = (
        ("pinhole", "pinhole", {}),
        ("brown", "brown", {}),
        ("polynomial3", "polynomial", {"order": 3}),
        ("polynomial4", "polynomial", {"order": 4}),
    )
    selection = select_model(
        s_nom,
        noisy(pixels, 3, 0.05),
        SENSOR,
        candidates,
        folds=4,
    )
    tie = selection.tie
    assert selection.best_label == tie["chosen"] == "brown"
    scores = {s.label: s for s in selection.scores}
    lowest = scores[tie["lowest_holdout"]]
    assert lowest.heldout_rms_px == min(s.heldout_rms_px for s in selection.scores)
    assert "brown" in tie["tied"] and "pinhole" not in tie["tied"]
    for label in tie["tied"]:  # every tied candidate within the recorded limit, none outside
        assert scores[label].heldout_rms_px <= tie["tie_limit_px"]
    for label in set(scores) - set(tie["tied"]):
        assert scores[label].heldout_rms_px > tie["tie_limit_px"]
    assert min(scores[t].n_params for t in tie["tied"]) == scores["brown"].n_params
    assert "fewest parameters" in tie["rule"]
