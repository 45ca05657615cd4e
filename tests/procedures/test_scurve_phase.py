"""The phase scan, the S-curve's default, reads the S-curve below the stage's accuracy
(sim-cao2019, noise off, the default scan: 10 x 10 phase nodes 0.1 px apart, each visited on the
4 x 4 pixels of a block; 2 frames a visit instead of 20, which with noise off give the same
means; the reference grid and the dark keep their default frames, whose stated noise the model
order is judged against).

A visit's commanded-scored error is its truth-scored error plus the stage's error of that move
(0.06 um = 0.006 px, independent per move) minus the fitted offset. A node averages 16 visits, so
per node ``e_commanded = e_truth + s``, ``s ~ N(0, sigma_stage^2 / 16)``: the commanded-scored
RMS over the m nodes is ``rms_truth^2 + (1 - 1/m) sigma^2 / 16`` in expectation, with a spread
from the cross term ``2 <e_truth, s>`` and the noise term's own scatter (as in
test_scurve_targets)."""

from __future__ import annotations

import numpy as np
import pytest

from station.runfile import Run
from tests.shipped import noise_free_scurve

PARAMS = {
    "frames_per_position": 2,
    "algorithms": "epsf_model",
    "read_noise_adu": 2.5,
    "gain_e_per_adu": 2.0,
}
VISITS = 16
# Issue 10 H: scored against the commanded moves, the default algorithm's figure within 1.5x of
# its truth-scored one (20 frames a visit: 1.35 / 1.33, docs/results.md; on 5 x 5 nodes 0.2 px
# apart the truth-scored figure is smaller and the ratio was 1.55 / 1.72).
COMMANDED_OVER_TRUTH_MAX = 1.5
PHASES_PER_AXIS = 10
NODES = PHASES_PER_AXIS**2


@pytest.fixture(scope="module")
def phase_run(sim_run):
    run_dir, section, data = noise_free_scurve(sim_run, PARAMS)
    return section, Run.open(run_dir).load_array("scurve"), data


def _stage_px(data) -> float:
    """The stage error per move (px): the simulator's accuracy and resolution rounding."""
    stage = data["sim"]["stage"]
    return np.hypot(stage["accuracy_um"], stage["resolution_um"] / np.sqrt(12)) / 10.0


def test_scan_visits_every_phase_on_every_pixel_of_the_block(phase_run):
    section, arrays, _ = phase_run
    assert section["scan"] == "phase" and section["positions"] == NODES * VISITS
    assert section["phase"] == {
        "nodes": NODES,
        "visits_per_node": VISITS,
        "stage_accuracy_stated_px": pytest.approx(0.006),
    }
    offsets = arrays["true_offset_px"]
    phases = np.unique(np.round(offsets % 1, 6) % 1)
    nodes_px = (np.arange(PHASES_PER_AXIS) + 0.5) / PHASES_PER_AXIS - 0.5  # no half pixel
    np.testing.assert_allclose(phases, np.sort(nodes_px % 1), atol=1e-9)
    # consecutive visits are neither on neighbouring phases nor on one pixel, most of the time
    pixel = np.round(offsets)
    assert np.mean(np.all(pixel[1:] == pixel[:-1], axis=1)) < 0.3


def test_commanded_scored_scurve_is_the_truth_plus_the_averaged_stage(phase_run):
    section, arrays, data = phase_run
    sigma = _stage_px(data) / np.sqrt(VISITS)
    cmd, truth = section["algorithms"]["epsf_model"], section["truth"]["epsf_model"]
    for axis in ("x", "y"):
        t, c = truth[f"rms_{axis}_px"], cmd[f"rms_{axis}_px"]
        expected_sq = t**2 + (1 - 1 / NODES) * sigma**2
        sd_sq = np.sqrt(2 * sigma**4 / NODES + 4 * sigma**2 * t**2 / NODES)
        print(f"\nepsf_model {axis}: truth {t:.4f}, commanded {c:.4f}, ratio {c / t:.2f}")
        assert abs(c**2 - expected_sq) < 4 * sd_sq
        # the debiased figure removes the stage part from the data alone (visit scatter)
        assert abs(cmd[f"rms_debiased_{axis}_px"] ** 2 - t**2) < 4 * sd_sq + 2 * sigma**2 / 3
        # each node's stated uncertainty is the stage's, averaged over its visits
        assert cmd[f"node_sigma_{axis}_px"] == pytest.approx(sigma, rel=0.4)
    diff = arrays["phase_err_epsf_model"] - arrays["truth_phase_err_epsf_model"]
    diff -= diff.mean(axis=0)
    chi2_dof = np.sum(diff**2) / sigma**2 / (2 * (NODES - 1))
    print(f"node commanded - truth: chi2/dof {chi2_dof:.2f}")
    assert abs(chi2_dof - 1) < 4 * np.sqrt(2 / (2 * (NODES - 1)))


def test_visit_scatter_is_the_stated_stage(phase_run):
    section, _, _ = phase_run
    scatter = section["algorithms"]["epsf_model"]["scatter"]
    truth_scatter = section["truth"]["epsf_model"]["scatter"]
    print(f"\nvisit scatter {scatter}\ntruth-scored {truth_scatter['visit_scatter_px']}")
    assert scatter["visit_scatter_dof"] == NODES * (VISITS - 1)
    assert scatter["stage_consistent"] is True
    bound = 4 * np.sqrt(2 / scatter["visit_scatter_dof"])
    for measured in scatter["stage_measured_px"]:
        assert abs(measured**2 / 0.006**2 - 1) < bound
    # against the truth the visits agree: the scatter is the stage's, not the centroid's
    assert max(truth_scatter["visit_scatter_px"]) < 0.006 / 4


def test_commanded_scored_figure_of_the_default_is_within_1p5_of_the_truth(phase_run):
    section, _, _ = phase_run
    default = section["default_algorithm"]
    assert default == "epsf_model"
    cmd, truth = section["algorithms"][default], section["truth"][default]
    for axis in ("x", "y"):
        ratio = cmd[f"rms_{axis}_px"] / truth[f"rms_{axis}_px"]
        print(f"\n{default} {axis}: commanded / truth {ratio:.2f}")
        assert ratio <= COMMANDED_OVER_TRUTH_MAX
