"""Accuracy targets of the distortion procedure on the station's own simulated chain (frames with
noise, averaged, the default centroid), scored against the simulator's truth: the full-size run
on sim-he2011, reduced runs on a second sensor (sim-wide25) and on a field-dependent PSF
(sim-fieldpsf, with field references). Fixed seeds (the configs' `[sim] seed`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from procedures.distortion.plan import reference_field_pixels, tagged
from procedures.steps import Acquire


def _section(run_dir: Path) -> dict:
    section = json.loads((run_dir / "results.json").read_text())["distortion"]
    assert "error" not in section, section
    return section


def _assert_targets(section: dict, focal_max_um: float, pp_sigma_max_px: float) -> None:
    truth = section["truth"]
    assert abs(truth["focal_error_um"]) <= focal_max_um
    assert abs(truth["focal_error_sigmas"]) <= 3.0
    assert np.all(np.abs(truth["principal_point_error_sigmas"]) <= 3.0)
    assert max(section["principal_point_sigma_px"]) <= pp_sigma_max_px
    assert section["holdout_rms_px"] <= 0.02
    ratio = section["angular_distance_calibrated_rad"] / section["angular_distance_classic_rad"]
    assert ratio <= 1 / 20


def test_field_reference_pixels_sit_on_axes_then_diagonals():
    points = reference_field_pixels(8, 0.7, 2001, 1001)
    centre = np.array([1000.0, 500.0])
    h = (points - centre) / centre
    assert np.allclose(np.hypot(*h.T), 0.7)
    assert np.allclose(h[:4], [[0.7, 0], [0, 0.7], [-0.7, 0], [0, -0.7]], atol=1e-12)
    assert np.allclose(np.abs(h[4:]), 0.7 / np.sqrt(2))


def test_tagged_sub_plan_forwards_records_and_returns_its_value():
    def plan():
        got = yield Acquire("a", pose=None, frames=1, meta={"role": "grid"})
        return got * 2

    outer = tagged(plan(), field_reference=3)
    step = next(outer)
    assert dict(step.meta) == {"role": "grid", "field_reference": 3}
    with pytest.raises(StopIteration) as stop:
        outer.send(21)
    assert stop.value.value == 42


@pytest.mark.timeout(900)  # wall time: room for a loaded machine
def test_full_size_he2011_meets_the_targets(sim_run):
    """Default plan: 21 x 21 points x 20 frames, rolls, reference built in the run."""
    section = _section(sim_run("sim-he2011", "distortion"))
    _assert_targets(section, focal_max_um=0.5, pp_sigma_max_px=0.25)
    assert section["model"] in ("brown", "partition")
    # the rotation method's roll centre agrees with the joint fit's image of the roll axis
    assert np.all(np.abs(section["roll_centre_difference_px"]) < 1.0)


@pytest.mark.timeout(900)  # wall time: room for a loaded machine
def test_reduced_run_on_another_sensor_meets_the_targets(sim_run):
    """25 deg field, 2048 px, barrel distortion: 11 x 11 points x 10 frames."""
    params = {"grid_n": 11, "frames_per_point": 10, "roll_steps": 0}
    section = _section(sim_run("sim-wide25", "distortion", **params))
    _assert_targets(section, focal_max_um=0.5, pp_sigma_max_px=0.25)


@pytest.mark.timeout(900)  # wall time: room for a loaded machine
def test_field_reference_library_on_a_field_dependent_psf(sim_run):
    """Coma and astigmatism growing to the edge: 4 field references (pupil model interpolated
    across the field) recover the chief-ray geometry; 7 x 7 points x 5 frames."""
    params = {
        "grid_n": 7,
        "frames_per_point": 5,
        "reference.frames_per_position": 5,
        "dark_frames": 5,
        "roll_steps": 0,
        "reference.field_points": 4,
    }
    section = _section(sim_run("sim-fieldpsf", "distortion", **params))
    assert section["references"]["mode"] == "interpolate"
    assert len(section["references"]["field_h"]) == 5
    # the off-axis references see the field astigmatism (Noll 5: 0.2 waves x 0.7^2 at 0.7),
    # relative to the defocus: (Z4, Z5) and (-Z4, -Z5) give the same ePSF (an even pupil phase
    # and its negative have the same PSF), so the fit's overall sign is a gauge
    off_axis = section["references"]["zernike_waves_rms"][1]
    relative = off_axis["5"] * np.sign(off_axis["4"])
    assert relative == pytest.approx(0.098, abs=0.02)
    truth = section["truth"]
    assert abs(truth["focal_error_sigmas"]) <= 3.0
    assert np.all(np.abs(truth["principal_point_error_sigmas"]) <= 3.0)
    assert np.all(np.abs(truth["principal_point_error_px"]) < 1.0)  # centre only: about 10 px
    assert section["holdout_rms_px"] <= 0.02
