"""Metrics: eq. 13 angular distance deviation, eq. 14 angle-set deviation, QUEST attitude."""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis.geometry import rotation_uvw
from station.analysis.metrics import (
    angle_set_deviation,
    angular_distance_deviation_rad,
    out_of_fold_vectors,
    quest,
    quest_attitude_errors_rad,
    rotation_angle_rad,
)
from station.errors import AnalysisError


def _vectors(n=20, seed=0):
    rng = np.random.default_rng(seed)
    t = np.tan(np.radians(rng.uniform(-8, 8, (n, 2))))
    v = np.column_stack([t, np.ones(n)])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _scaled(v, factor):
    """Vectors whose angle from the boresight is scaled: angular distances change."""
    w = v.copy()
    w[:, :2] *= factor
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def test_eq13_zero_for_rotation_and_ordered_vs_upper():
    v = _vectors()
    rotated = v @ rotation_uvw(3, -2, 40).T
    assert angular_distance_deviation_rad(rotated, v) < 1e-12
    w = _scaled(v, 1.001)
    ordered = angular_distance_deviation_rad(w, v)
    upper = angular_distance_deviation_rad(w, v, pairs="upper")
    assert ordered > 0 and np.isclose(ordered / upper, np.sqrt(2))
    with pytest.raises(AnalysisError):
        angular_distance_deviation_rad(w, v, pairs="all")


def test_eq13_value_by_hand():
    v = _vectors(3)
    w = _scaled(v, 1.01)
    ang = lambda a, b: np.arccos(np.clip(a @ b, -1, 1))  # noqa: E731
    total = sum((ang(w[i], w[j]) - ang(v[i], v[j])) ** 2 for i in range(3) for j in range(3))
    expected = np.sqrt(2 / (3 * 4) * total) / np.sqrt(3)
    assert np.isclose(angular_distance_deviation_rad(w, v), expected, rtol=1e-6)


def test_eq14_signed_and_absolute():
    v = _vectors()
    wider = angle_set_deviation(_scaled(v, 1.01), v)
    assert wider.n_pairs == 190
    assert wider.signed < 0  # measured angles larger than the reference ones
    assert np.isclose(wider.absolute, -wider.signed)
    mixed = angle_set_deviation(v + np.random.default_rng(1).normal(0, 1e-4, v.shape), v)
    assert mixed.absolute > abs(mixed.signed)


@pytest.mark.parametrize("angles", [(1, 2, 3), (30, -50, 170), (0, 0, 180)])
def test_quest_recovers_attitude(angles):
    ref = _vectors(10, seed=2)
    ref[5:] = np.random.default_rng(3).normal(size=(5, 3))
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    att = rotation_uvw(*angles)
    q, est = quest(ref @ att.T, ref)
    assert np.isclose(np.linalg.norm(q), 1.0)
    assert rotation_angle_rad(est @ att.T) < 1e-9


def test_quest_attitude_errors_sets_of_10():
    v = _vectors(35)
    att = rotation_uvw(0.1, 0.2, 0.3)
    errs = quest_attitude_errors_rad(v @ att.T, v, 10, true_attitude=att)
    assert errs.shape == (3,) and np.all(errs < 1e-9)
    noisy = v + np.random.default_rng(4).normal(0, 1e-5, v.shape)
    assert np.all(quest_attitude_errors_rad(noisy, v) > 0)
    with pytest.raises(AnalysisError):
        quest_attitude_errors_rad(v[:5], v[:5], 10)


def test_out_of_fold_vectors_use_a_model_without_the_point():
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(20, 3)) + [0, 0, 8]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    pixels = directions[:, :2] / directions[:, 2:3]
    seen = []

    def fit(d, p):  # an exact model that records the training points it was given
        seen.append(len(d))
        return lambda q: np.column_stack([q, np.ones(len(q))])

    vectors = out_of_fold_vectors(directions, pixels, fit, folds=4)
    assert np.allclose(vectors, directions)
    assert seen == [15, 15, 15, 15]
    with pytest.raises(AnalysisError):
        out_of_fold_vectors(directions, pixels, fit, folds=1)
