"""`station study scurve`: the S-curve's scored quantities (every algorithm's systematic RMS and
random error per axis) on a tiny phase scan, `--stage-error-factor` reaching the simulated stage,
and the run's own scatter check flagging a stage worse than `[stage]` states."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from station.app import study as studies
from station.app.cli import main
from station.app.presets import cli_args, preset
from station.config import load_config, load_config_dict

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
CAO = CONFIGS / "sim-cao2019.toml"
# a tiny phase scan: 7 x 7 phase nodes (enough for the fit's 3 harmonics), 2 x 2 pixels a
# phase, 2 frames a visit; a 2 x 2 reference grid of 2 frames; two algorithms
TINY = preset("scurve", "phase-tiny", algorithms="cog,gauss")


def test_stage_error_factor_reaches_the_simulated_stage():
    data = tomllib.loads(CAO.read_text())
    stated_um = data["stage"]["accuracy_um"]
    same, record = studies.perturbed_config(data, 10, 0)
    assert same["sim"]["stage"]["accuracy_um"] == pytest.approx(stated_um)
    assert "stage_error_factor" not in record
    worse, record = studies.perturbed_config(data, 10, 0, stage_error_factor=2.0)
    config = load_config_dict(worse, "trial")  # the config the trial's bench is assembled from
    assert config.sim.stage.accuracy_um == pytest.approx(2 * stated_um)
    assert config.stage.accuracy_um == pytest.approx(stated_um)  # what the procedures read
    assert record["stage_error_factor"] == 2.0
    assert record["stage_accuracy_um"] == pytest.approx(2 * stated_um)
    assert data["sim"]["stage"]["accuracy_um"] == pytest.approx(stated_um)  # input untouched
    with pytest.raises(studies.StudyError, match="finite and >= 0"):
        studies.perturbed_config(data, 10, 0, stage_error_factor=-1.0)


def test_stage_error_factor_is_kept_in_the_study_header(tmp_path):
    header = studies.create_study(
        tmp_path / "s", "scurve", load_config(CAO), 1, TINY, 3, stage_error_factor=2.5
    )
    assert json.loads((tmp_path / "s" / "study.json").read_text())["stage_error_factor"] == 2.5
    spec = studies._spec(header, None)
    assert spec["stage_error_factor"] == 2.5
    data, _ = studies.perturbed_config(spec["config"], spec["base_seed"], 0, 2.5)
    assert data["sim"]["stage"]["accuracy_um"] == pytest.approx(2.5 * 0.06)


def test_study_mean_truth_has_the_population_variance():
    rng = np.random.default_rng(3)
    values = rng.normal(5.0, 2.0, 4000)
    items = [{"value": v, "truth": "study mean", "error": None} for v in values]
    errors = studies._errors(items)
    assert abs(errors.mean()) < 1e-9
    assert abs(errors.std() - 2.0) < 4 * 2.0 / math.sqrt(2 * 4000)


def test_flag_rates_count_each_check_and_the_default_algorithm():
    checks = [{"a.stage_consistent": k > 0, "b.stage_consistent": None} for k in range(4)]
    done = [{"checks": {"default_algorithm": "a", **c}} for c in checks]
    rates = {f["check"]: f for f in studies.flag_rates(done)}
    assert rates["a.stage_consistent"]["flagged"] == 1
    assert rates["default algorithm.stage_consistent"]["rate"] == 0.25
    lo, hi = rates["a.stage_consistent"]["rate_ci95"]
    assert lo < 0.25 < hi
    assert "b.stage_consistent" not in rates  # no verdict (None) is not counted


@pytest.mark.slow
def test_station_study_scurve_scores_every_algorithm(tmp_path):
    args = ["study", "scurve", "--config", CAO, "--trials", 2, "--seed", 900, "--workers", 1]
    args += ["--out", tmp_path, "--name", "s"]
    args += cli_args(TINY)
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    study_dir = tmp_path / "s"
    trials = studies.read_trials(study_dir)
    assert sorted(trials) == [0, 1]
    for record in trials.values():
        assert record["status"] == "done", record.get("error")
        names = {q["name"] for q in record["quantities"]}
        assert names == {
            f"{a}_{kind}_{axis}"
            for a in ("cog", "gauss")
            for kind in ("systematic_rms", "systematic_rms_corrected", "random")
            for axis in "xy"
        }
        for q in record["quantities"]:
            assert math.isfinite(q["sigma"]) and q["sigma"] > 0, q
            assert math.isfinite(q["value"]) and q["value"] > 0, q
            if q["truth"] == "run":
                assert math.isfinite(q["error"]), q
        assert isinstance(record["checks"]["cog.stage_consistent"], bool)
    summary = json.loads((study_dir / "summary.json").read_text())
    assert {c["name"] for c in summary["coverage"]} == names
    assert all(c["trials"] == 2 and math.isfinite(c["within_U"]) for c in summary["coverage"])
    assert any(f["check"] == "default algorithm.stage_consistent" for f in summary["flags"])
    page = (study_dir / "report" / "index.html").read_text()
    assert "flag rate" in page and "study mean" in page


@pytest.mark.slow
def test_a_stage_four_times_worse_is_flagged_by_the_scatter_check(tmp_path):
    header = studies.create_study(
        tmp_path / "s", "scurve", load_config(CAO), 1, TINY, 901, stage_error_factor=4.0
    )
    record = studies.run_trial(studies._spec(header, None), 0)
    assert record["status"] == "done", record.get("error")
    assert record["perturbation"]["stage_accuracy_um"] == pytest.approx(0.24)
    # gauss: a shallow S-curve, so the visits' scatter is the stage's and the noise's
    assert record["checks"]["gauss.stage_consistent"] is False
    scatter = record["checks"]["budget_inputs"]["algorithms"]["gauss"]["scatter"]
    measured = np.array(scatter["stage_measured_px"])
    assert np.all(measured > 2 * scatter["stage_stated_px"])  # about 4x


def test_corrected_rms_removes_the_noise_bias():
    from procedures.budgets import corrected_rms  # noqa: PLC0415

    rng = np.random.default_rng(11)
    m, sigma = 49, 0.003
    true = np.sqrt(2) * 0.0025 * np.sin(2 * np.pi * (np.arange(m) + 0.5) / m)
    true_rms = np.sqrt(np.mean((true - true.mean()) ** 2))
    values, us, raw = [], [], []
    for _ in range(2000):
        e = true + rng.normal(0, sigma, m)
        rms = float(np.sqrt(np.mean((e - e.mean()) ** 2)))
        value, u = corrected_rms(rms, sigma, m)
        raw.append(rms)
        values.append(value)
        us.append(u)
    values, us = np.array(values), np.array(us)
    # the raw RMS is biased up by about sigma^2 / (2 rms); the corrected one is not (its mean
    # within 4 standard errors plus the small low bias of a square root, 0.1 u)
    assert np.mean(raw) - true_rms > 0.001
    tolerance = 4 * values.std() / np.sqrt(len(values)) + 0.1 * np.mean(us)
    assert abs(values.mean() - true_rms) < tolerance
    # and its stated u matches its scatter within 25 %
    assert 0.75 < values.std() / np.mean(us) < 1.25


@pytest.mark.parametrize("df", [None, 6.0])  # normal, and Student's t (kurtosis 6)
def test_pooled_std_uncertainty_follows_the_tails(df):
    from procedures.budgets import pooled_std_uncertainty  # noqa: PLC0415

    rng = np.random.default_rng(17)
    n_pos, n_frames, trials = 196, 5, 1500
    stds, us = [], []
    for _ in range(trials):
        shape = (n_pos, n_frames)
        e = rng.normal(0, 1, shape) if df is None else rng.standard_t(df, shape)
        d = e - e.mean(axis=1, keepdims=True)
        s = float(np.sqrt(np.sum(d**2) / (n_pos * (n_frames - 1))))
        kurtosis = float(np.mean(d**4) / np.mean(d**2) ** 2)
        stds.append(s)
        us.append(pooled_std_uncertainty(s, kurtosis, n_frames, n_positions=n_pos))
    ratio = np.std(stds) / np.mean(us)
    # the spread of the 1500 standard deviations is known to about 1.8 % (4 sigma: 0.08, plus
    # the kurtosis estimate's own scatter for the t errors)
    assert abs(ratio - 1.0) < (0.08 if df is None else 0.15), ratio
    if df is None:  # normal errors: the textbook s / sqrt(2 dof)
        assert np.mean(us) == pytest.approx(np.mean(stds) / np.sqrt(2 * n_pos * 4), rel=0.02)
