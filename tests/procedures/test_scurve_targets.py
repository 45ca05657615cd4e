"""S-curve procedure targets on the simulated benches, noise on (run with ``-s`` for the figures).

1. sim-cao2019, full grid scan (``scan = grid``: 21 x 11 positions x 20 frames, own 4 x 4 x 20
   reference), noise on and noise off with the same seed: the randomness is keyed by (seed, step,
   frame), so both runs see the same stage errors and the same truth. A third analysis takes the
   noise-free scan with the noisy run's reference (its steps copied over, same indices). Then,
   per algorithm (truth-scored, errors ``e`` per position):

       e_noisy = e_mixed + n,   n: mean of 20 single-frame errors, var sigma^2 / 20 per position
       e_mixed = e_clean + r,   r: the reference's own noise (16 images of 20 frames)

   so ``E[rms_noisy^2] = rms_mixed^2 + (1 - 1/n) sigma^2 / 20``, with a spread from the cross term
   ``2 <e_mixed, n>`` and the noise term's own scatter (derived in `_rms_prediction`).
   The noise-free run fixes the noise model to the noisy run's estimate: with noise off there is
   none to estimate, and the weighted fits' systematic depends on the weights.
2. Scoring against commanded moves adds the stage's random error (0.06 um = 0.006 px per move):
   ``rms_commanded^2 = rms_truth^2 + rms_stage^2 + 2 cov``.
3. sim-cao2019-lab (the paper's lab bench), reduced grid scan: the ranking of the algorithms.
"""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from procedures.engine import analyze_run
from procedures.scurve import Scurve
from station.files import record_written
from station.runfile import Run
from tests.shipped import NOISE_OFF

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
ALGORITHMS = "cog,cog_sine,resampling,epsf_model"
UNBIASED = ("resampling", "epsf_model")  # fits whose mean over noisy frames is the noise-free fit
FRAMES = 20
AXES = ("x", "y")


def _shipped(name: str) -> dict:
    """The TOML data of shipped config `name`; its detector noise is on (the noisy runs are the
    shipped bench's)."""
    data = tomllib.loads((CONFIGS / name).read_text(encoding="utf-8"))
    assert data["sim"]["detector"]["noise"] is True
    return data


def _load(run_dir: Path) -> tuple[dict, dict]:
    section = json.loads((run_dir / "results.json").read_text())["scurve"]
    assert "error" not in section, section
    return section, Run.open(run_dir).load_array("scurve")


def _noisy_reference_clean_scan(noisy: Path, clean: Path, out: Path) -> Path:
    """A copy of the noise-free run whose reference steps (locate, dark, grid) are the noisy
    run's: same indices, poses and stage errors, so only the reference's noise differs."""
    shutil.copytree(clean, out)
    for step in Run.open(noisy).steps():
        if step.meta.get("role") != "scan":
            name = f"{step.index:06d}.npz"
            shutil.copyfile(noisy / "steps" / name, out / "steps" / name)
            record_written(out / "steps" / name)  # replaced on purpose: in the run's index
    return out


@pytest.fixture(scope="module")
def cao(sim_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("cao")
    data = _shipped("sim-cao2019.toml")
    noisy = sim_run("sim-cao2019", "scurve", scan="grid", algorithms=ALGORITHMS)
    model = _load(noisy)[0]["noise_model"]
    fixed = {
        "scan": "grid",
        "algorithms": ALGORITHMS,
        "read_noise_adu": model["read_noise_adu"],
        "gain_e_per_adu": model["gain_e_per_adu"],
    }
    clean = sim_run("sim-cao2019", "scurve", config_edits=NOISE_OFF, **fixed)
    mixed = _noisy_reference_clean_scan(noisy, clean, out / "mixed")
    analyze_run(mixed, Scurve(**fixed))
    paths = {"noisy": noisy, "clean": clean, "mixed": mixed}
    runs = {key: _load(path) for key, path in paths.items()}
    return runs, data


def _centred(errors: np.ndarray) -> np.ndarray:
    return errors - errors.mean(axis=0)


def _rms(errors: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(_centred(errors) ** 2, axis=0))


def _rms_prediction(base: np.ndarray, var_px2: float) -> tuple[float, float]:
    """Expected RMS (px) of ``base + noise`` (noise: independent, variance `var_px2` per
    position, one axis of `base [n]`), and the standard deviation of that RMS.

    ``rms^2 = rms_base^2 + 2 <b, n> + <n^2>`` (all centred): E = rms_base^2 + (1 - 1/n) var;
    Var = 4 var sum(b_c^2) / n^2 + 2 var^2 / n. The RMS's spread is sd(rms^2) / (2 rms)."""
    n = len(base)
    b = base - base.mean()
    expected_sq = np.mean(b**2) + (1 - 1 / n) * var_px2
    sd_sq = np.sqrt(4 * var_px2 * np.sum(b**2) / n**2 + 2 * var_px2**2 / n)
    expected = float(np.sqrt(expected_sq))
    return expected, float(sd_sq / (2 * expected))


def test_runs_share_stage_errors_and_truth(cao):
    runs, _ = cao
    truth = runs["noisy"][1]["truth_px"]
    np.testing.assert_allclose(runs["clean"][1]["truth_px"], truth, atol=1e-9)
    np.testing.assert_allclose(runs["mixed"][1]["truth_px"], truth, atol=1e-9)
    assert runs["noisy"][0]["positions"] == 231
    assert runs["noisy"][0]["frames_per_position"] == FRAMES


@pytest.mark.parametrize("name", UNBIASED)
def test_scan_noise_only_adds_its_expected_scatter(cao, name):
    """noisy minus mixed (same reference, same truth): per position the mean of 20 noisy
    frames scatters about the noise-free fit by random / sqrt(20), no more, no less."""
    runs, _ = cao
    noisy_section, noisy = runs["noisy"]
    diff = _centred(noisy[f"truth_err_{name}"] - runs["mixed"][1][f"truth_err_{name}"])
    n = len(diff)
    for k, axis in enumerate(AXES):
        sigma = noisy_section["truth"][name][f"random_{axis}_px"]
        chi2_dof = np.sum(diff[:, k] ** 2) / (sigma**2 / FRAMES) / (n - 1)
        bound = 4 * np.sqrt(2 / (n - 1))
        print(f"\n{name} {axis}: chi2/dof {chi2_dof:.3f} (1 +- {bound:.2f})")
        assert abs(chi2_dof - 1) < bound


@pytest.mark.parametrize("name", UNBIASED)
def test_noisy_systematic_rms_matches_noise_free_with_noise_accounted(cao, name):
    runs, _ = cao
    noisy_section, noisy = runs["noisy"]
    clean = runs["clean"][1][f"truth_err_{name}"]
    mixed = runs["mixed"][1][f"truth_err_{name}"]
    measured = _rms(noisy[f"truth_err_{name}"])
    for k, axis in enumerate(AXES):
        sigma = noisy_section["truth"][name][f"random_{axis}_px"]
        expected, sd = _rms_prediction(mixed[:, k], sigma**2 / FRAMES)
        reference_part = _rms(mixed - clean)[k]
        print(
            f"\n{name} {axis}: truth RMS noise-free {_rms(clean)[k]:.5f}, + reference noise "
            f"{_rms(mixed)[k]:.5f} (its part {reference_part:.5f}), noisy {measured[k]:.5f}, "
            f"expected {expected:.5f} +- {sd:.5f}"
        )
        assert abs(measured[k] - expected) < 4 * sd
        # The reference is 16 images of 20 frames: its noise enters a position's error at most
        # like one more 20-frame mean (sigma^2 / 20), seen through >= 16 independent images:
        # a 4-sigma upper bound of 1 + 4 sqrt(2 / 16) on the variance ratio.
        assert reference_part < sigma / np.sqrt(FRAMES) * np.sqrt(1 + 4 * np.sqrt(2 / 16))


@pytest.mark.parametrize("name", UNBIASED)
def test_stated_single_frame_sigma_covers_the_frame_scatter(cao, name):
    """The fits' stated single-frame sigma against the frame-to-frame scatter of the
    truth-scored error: 231 x 20 frames per axis, binomial sd 0.007 (68 %) and 0.003 (95 %),
    so the bands 0.62-0.74 and 0.92-0.98 hold the nominal values by more than 4 sd."""
    section = cao[0]["noisy"][0]
    coverage = section["truth"][name]["random_coverage"]
    print(
        f"\n{name}: stated {section['algorithms'][name]['stated_random_x_px']:.5f} px, {coverage}"
    )
    for axis in "xy":
        assert coverage[f"frames_{axis}"] >= 4000
        assert 0.62 <= coverage[f"within_1_sigma_{axis}"] <= 0.74
        assert 0.92 <= coverage[f"within_2_sigma_{axis}"] <= 0.98


def test_commanded_scoring_is_limited_by_the_stage_accuracy(cao):
    runs, data = cao
    section, arrays = runs["noisy"]
    stage = data["sim"]["stage"]
    pitch_um = data["sensor"]["pixel_pitch_um"]
    sigma_stage = np.sqrt(stage["accuracy_um"] ** 2 + stage["resolution_um"] ** 2 / 12) / pitch_um
    stage_px = _centred(arrays["truth_px"] - arrays["true_offset_px"])
    n = len(stage_px)
    ratio = np.mean(stage_px**2, axis=0) / sigma_stage**2
    print(f"\nstage error RMS {np.sqrt(np.mean(stage_px**2, axis=0))} px, model {sigma_stage:.4f}")
    assert np.all(np.abs(ratio - 1) < 4 * np.sqrt(2 / (n - 1)))
    rms_stage = np.sqrt(np.mean(stage_px**2, axis=0))
    for name in ALGORITHMS.split(","):
        for k, axis in enumerate(AXES):
            truth = section["truth"][name][f"rms_{axis}_px"]
            commanded = section["algorithms"][name][f"rms_{axis}_px"]
            expected = np.hypot(truth, rms_stage[k])
            sd = 2 * truth * sigma_stage / np.sqrt(n) / (2 * expected)  # the cross term
            print(f"{name} {axis}: truth {truth:.4f}, commanded {commanded:.4f} ({expected:.4f})")
            assert abs(commanded - expected) < 4 * sd + 1e-6
    # the best algorithm is below the stage's floor when truth-scored, at it when commanded
    best = section["truth"]["epsf_model"]
    assert max(best["rms_x_px"], best["rms_y_px"]) < sigma_stage / 2
    floor = sigma_stage * (1 - 4 * np.sqrt(2 / (n - 1))) ** 0.5
    for axis in AXES:
        assert section["algorithms"]["epsf_model"][f"rms_{axis}_px"] > floor


def test_lab_bench_ranks_the_algorithms_like_the_paper(sim_run):
    """Cao et al. 2019 lab: CoG 0.148, CoG + sine 0.024, resampling 0.008 px (reduced scan)."""
    _shipped("sim-cao2019-lab.toml")
    params = {"scan": "grid", "algorithms": ALGORITHMS, "span_x_px": 1.0, "span_y_px": 0.5}
    section, _ = _load(sim_run("sim-cao2019-lab", "scurve", **params))
    assert section["positions"] == 66
    worst = {
        name: max(stats["rms_x_px"], stats["rms_y_px"]) for name, stats in section["truth"].items()
    }
    print(f"\nlab truth RMS (worse axis): {worst}")
    assert worst["cog_sine"] < worst["cog"] / 3
    assert worst["resampling"] < 0.7 * worst["cog_sine"]
    assert worst["epsf_model"] < worst["cog_sine"] / 2
    # 0.06 um is 0.016 px on 3.75 um pixels: commanded-scored figures sit on that floor
    commanded = section["algorithms"]["epsf_model"]
    assert min(commanded["rms_x_px"], commanded["rms_y_px"]) > 2 * worst["epsf_model"]
