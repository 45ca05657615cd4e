"""The sky check's per-frame fit against closed forms: QUEST on noise-free pairs, eq. 13 and
eq. 14 of a frame with one star moved by a known angle, and the stated attitude sigma against
the scatter of QUEST over noisy draws (fixed seed, 4-sigma bounds)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from procedures.sky.lines import fit_line, line_figures
from station.analysis.metrics import angle_set_deviation, angular_distance_deviation_rad

ARCSEC = np.radians(1.0 / 3600.0)


def _field(n: int, half_deg: float, seed: int) -> np.ndarray:
    """n unit vectors within `half_deg` of +Z (the boresight)."""
    rng = np.random.default_rng(seed)
    t = np.tan(np.radians(half_deg)) * rng.uniform(-1, 1, (n, 2))
    v = np.column_stack([t, np.ones(n)])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_fit_recovers_the_rotation_and_leaves_no_residual():
    body = _field(40, 8.0, 1)
    rotation = Rotation.from_euler("zyx", [40.0, -70.0, 155.0], degrees=True).as_matrix()
    reference = body @ rotation  # body = rotation @ reference
    attitude, comps, _ = fit_line(body, reference)
    assert np.abs(attitude - rotation).max() < 1e-12
    assert np.abs(comps).max() < 1e-6  # arcsec


def test_eq13_and_eq14_of_one_moved_star_by_hand():
    """Three stars, the third moved by e along the great circle away from the first two (all
    on one line): two pair angles grow by e, one is unchanged."""
    angles = np.radians([0.0, 2.0, 5.0])
    e = 3 * ARCSEC
    reference = np.column_stack([np.sin(angles), np.zeros(3), np.cos(angles)])
    moved = angles + np.array([0.0, 0.0, e])
    measured = np.column_stack([np.sin(moved), np.zeros(3), np.cos(moved)])
    n = 3
    # eq. 13, ordered pairs: 4 of the 6 off-diagonal pairs differ by e
    expected = np.sqrt(2.0 / (n * (n + 1)) * 4 * e**2) / np.sqrt(n)
    assert angular_distance_deviation_rad(measured, reference) == pytest.approx(expected, rel=1e-6)
    j = angle_set_deviation(measured, reference)
    theta = np.radians([5.0, 3.0])  # the pairs (1, 3), (2, 3)
    assert j.signed == pytest.approx(np.sum(np.sin(theta) - np.sin(theta + e)), rel=1e-6)
    assert j.absolute == pytest.approx(-j.signed, rel=1e-9)
    figures = line_figures(measured, reference)
    assert figures["eq13_rad"] == pytest.approx(expected, rel=1e-6)


def test_stated_attitude_sigma_matches_the_scatter_of_quest():
    """Isotropic noise of s arcsec per axis on 60 stars of a 10 deg field: the stated
    cross-boresight and roll sigma agree with the spread of 400 fitted attitudes."""
    rng = np.random.default_rng(2024)
    reference = _field(60, 5.0, 3)
    s = 2.0 * ARCSEC
    errors, stated = [], []
    for _ in range(400):
        noise = rng.normal(0.0, s, reference.shape)
        body = reference + noise - np.sum(noise * reference, axis=1, keepdims=True) * reference
        body /= np.linalg.norm(body, axis=1, keepdims=True)
        attitude, _, sigma = fit_line(body, reference)
        errors.append(Rotation.from_matrix(attitude).as_rotvec())
        stated.append([sigma.cross_boresight_arcsec, sigma.roll_arcsec])
    errors = np.degrees(np.array(errors)) * 3600
    cross = np.sqrt(np.mean(errors[:, :2] ** 2))
    roll = np.sqrt(np.mean(errors[:, 2] ** 2))
    stated = np.median(stated, axis=0)
    # an RMS of 800 (cross) or 400 (roll) normal draws: relative standard error 2.5 % / 3.5 %
    assert cross == pytest.approx(stated[0], rel=4 * 0.025)
    assert roll == pytest.approx(stated[1], rel=4 * 0.036)
    assert stated[1] > 5 * stated[0]  # roll is the weak axis of a narrow field
