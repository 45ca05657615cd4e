"""`station study` on a local Dask cluster of 2 workers on 127.0.0.1: trials recorded one file
each, a failing trial recorded and not fatal, resume finishes the rest, the coverage summary
and report written; an unreachable scheduler is a clear error naming the address."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pytest

from station.analysis.coverage import binomial_interval, region_coverage, scalar_coverage
from station.app import study as studies
from station.app.presets import preset
from station.config import load_config
from station.errors import ConfigError
from station.report.study import write_study_report

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
# reduced distortion run: 7 x 7 field points, Brown model, few frames, no roll circles
REDUCED = preset("distortion", "study-grid7")


def test_coverage_of_honest_and_optimistic_sigmas():
    rng = np.random.default_rng(5)
    errors = rng.normal(0.0, 2.0, 4000)
    honest = scalar_coverage("x", "px", errors, np.full(4000, 2.0))
    # binomial sd at n = 4000: 0.0074 (68 %), 0.0033 (95 %); bounds at > 4 sd
    assert abs(honest.within_1_sigma - 0.6827) < 0.03
    assert abs(honest.within_u - 0.9545) < 0.014
    assert abs(honest.z_rms - 1.0) < 0.05
    optimistic = scalar_coverage("x", "px", errors, np.full(4000, 1.0))
    assert optimistic.within_1_sigma < 0.45 and optimistic.within_u_ci[1] < 0.75
    lo, hi = binomial_interval(272, 400)
    assert lo < 0.68 < hi and hi - lo < 0.1
    region = region_coverage("pp", rng.normal(0, 1, (4000, 2)), np.ones((4000, 2)), 0.6827)
    assert abs(region["within"] - 0.6827) < 0.03


def test_coverage_verdict_uses_the_band_only_with_enough_trials():
    nominal = 0.6827
    small = studies.coverage_verdict(
        "f", "1 sigma", 2, 1.0, binomial_interval(2, 2), nominal, studies.ONE_SIGMA_BAND
    )
    assert small["ok"] and "consistent" in small["text"] and "from 400 trials" in small["text"]
    none_within = studies.coverage_verdict(
        "f", "1 sigma", 40, 0.0, binomial_interval(0, 40), nominal, studies.ONE_SIGMA_BAND
    )
    assert not none_within["ok"] and "NOT consistent" in none_within["text"]
    for hits, ok in ((280, True), (320, False)):  # 0.70 inside 0.62-0.74, 0.80 outside
        verdict = studies.coverage_verdict(
            "f",
            "1 sigma",
            400,
            hits / 400,
            binomial_interval(hits, 400),
            nominal,
            studies.ONE_SIGMA_BAND,
        )
        assert verdict["ok"] is ok and "the band 62-74 %" in verdict["text"]


def test_perturbations_follow_the_stated_specifications():
    import tomllib

    data = tomllib.loads((CONFIGS / "sim-he2011.toml").read_text())
    data["bench"]["mounting_tolerance_deg"] = 0.01
    data["stage"]["accuracy_um"] = 0.2
    data["collimator"]["intensity_stability"] = 0.002
    a, rec_a = studies.perturbed_config(data, 100, 3)
    b, rec_b = studies.perturbed_config(data, 100, 3)
    c, _ = studies.perturbed_config(data, 100, 4)
    assert a == b and rec_a == rec_b  # reproducible per trial
    assert a["sim"]["seed"] == 103 and c["sim"]["seed"] == 104
    assert a["sim"]["stage"]["accuracy_um"] == 0.2
    assert a["sim"]["collimator"]["drift_fraction"] == 0.002
    drawn = np.array(a["sim"]["geometry"]["mounting_misalignment_deg"])
    assert np.all(np.abs(drawn - [0.05, -0.03, 0.2]) < 0.05)  # 5 sigma
    assert drawn.tolist() != c["sim"]["geometry"]["mounting_misalignment_deg"]
    assert data["sim"]["seed"] == 2011  # the input is not modified


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_names_the_address():
    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(studies.StudyError, match=address.replace(".", r"\.")):
        studies.connect(address, 1)


def _worker_environment() -> dict[str, str | None]:
    import os  # noqa: PLC0415  (runs on the worker)

    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MALLOC_TRIM_THRESHOLD_")
    return {key: os.environ.get(key) for key in keys}


def test_local_workers_are_single_threaded_with_the_default_allocator(monkeypatch):
    # Dask's own default MALLOC_TRIM_THRESHOLD_ made every large temporary array a fresh mmap:
    # trials ran ~1.4x slower on a worker and two workers scaled 1.56x instead of 1.9x
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    client, cluster = studies.connect(None, 1)
    try:
        environments = list(client.run(_worker_environment).values())
    finally:
        client.close()
        cluster.close()
    assert environments == [
        {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MALLOC_TRIM_THRESHOLD_": None}
    ]


@pytest.mark.slow
def test_study_on_a_local_cluster_resumes_after_a_kill(tmp_path, sim_run):
    config = load_config(CONFIGS / "sim-he2011.toml")
    # one shared reference and the resampling centroid keep the trials short (the Dask
    # machinery is under test here, not the accuracy)
    reference = sim_run("sim-he2011", "reference-psf", "tiny")
    params = {**REDUCED, "algorithm": "resampling", "reference.run": str(reference)}
    study_dir = tmp_path / "study"
    header = studies.create_study(study_dir, "distortion", config, 3, params, base_seed=40)
    with pytest.raises(studies.StudyError, match="not empty"):
        studies.create_study(study_dir, "distortion", config, 3, params)
    # a study cut short after its first trial: only one file is there
    first = studies.run_trial(studies._spec(header, None), 0)
    assert first["status"] == "done", first.get("error")
    (study_dir / "trials" / "000000.json").write_text(json.dumps(first))
    (study_dir / "trials" / "000001.json").write_text('{"trial": 1, "sta')  # killed mid-write
    # the resumed study runs trials 1 and 2 on two workers
    seen = []
    results = studies.run_trials(
        study_dir, header, workers=2, on_trial=lambda r, n, t: seen.append(r["trial"])
    )
    assert sorted(seen) == [1, 2] and sorted(results) == [0, 1, 2]
    assert all(r["status"] == "done" for r in results.values())
    assert len({r["worker_pid"] for k, r in results.items() if k > 0}) >= 1
    summary, z_values = studies.summarize(study_dir, header, results)
    names = {c["name"] for c in summary["coverage"]}
    assert names == {"focal_length", "principal_point_x", "principal_point_y"}
    assert all(c["trials"] == 3 for c in summary["coverage"])
    page = write_study_report(study_dir, summary, z_values)
    assert "Coverage of the stated uncertainties" in page.read_text()
    assert (study_dir / "report" / "z_focal_length.png").stat().st_size > 1000


def test_failing_trial_is_recorded_not_fatal(tmp_path):
    config = load_config(CONFIGS / "sim-he2011.toml")
    with pytest.raises(ConfigError, match="algorithm: unknown centroid algorithm 'nope'"):
        studies.create_study(tmp_path / "bad", "distortion", config, 1, {"algorithm": "nope"})
    header = studies.create_study(tmp_path / "s", "distortion", config, 1, dict(REDUCED))
    spec = studies._spec(header, None)
    spec["params"]["algorithm"] = "nope"  # a trial that fails on its worker
    record = studies.run_trial(spec, 0)
    assert record["status"] == "failed"
    assert "nope" in record["error"]["message"]
