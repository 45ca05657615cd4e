"""reference-psf: which registration of the grid offsets is used and why, on simulated benches
(noise off, noise stated), scored against the simulator's true offsets; and the report's
reference section shows it.

- sim-cao2019 (its optics inside the pupil model): the pupil model's fit reaches the noise, so
  it registers the offsets (behaviour unchanged).
- the same bench with trefoil (Noll 9, outside the fitted Noll set) and the stage's accuracy
  stated: the fit does not reach the noise, the offsets are registered model-free, and they are
  no worse than the commanded ones (the pupil model's are three times worse). With 4 frames
  per grid position instead of 20 the same mismatch is within the grid's noise (chi2/dof about
  1.1) and the pupil model would be kept.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from procedures.reference_psf import grid_relative_flux
from procedures.registry import BUILT_IN
from station.app.runner import run_single
from station.config import load_config_dict
from station.report import write_report

CONFIGS = Path(__file__).resolve().parents[2] / "station" / "configs"
# 20 frames per grid position; the choice between the two registrations (registration = auto,
# the default of every procedure, stated here all the same)
STATED = {"read_noise_adu": 2.5, "gain_e_per_adu": 2.0, "registration": "auto"}


def _run(tmp_path: Path, name: str, trefoil: bool, params: dict) -> tuple[Path, dict]:
    data = tomllib.loads((CONFIGS / "sim-cao2019.toml").read_text(encoding="utf-8"))
    data["sim"]["detector"]["noise"] = False
    if trefoil:
        data["sim"]["optics"]["zernike_waves_rms"] = {"4": 0.6, "9": 0.04}
        data["stage"]["accuracy_um"] = 0.06
    config = load_config_dict(data, name)
    run = run_single(
        "reference-psf", config, tmp_path, params, name=name, progress_mode="quiet", report=False
    )
    section = json.loads((run / "results.json").read_text())["reference-psf"]
    assert "error" not in section, section
    return run, section


@pytest.fixture(scope="module")
def trefoil(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("trefoil"), "trefoil", True, STATED)


def test_in_family_bench_keeps_the_pupil_model(tmp_path):
    _, section = _run(tmp_path, "cao", False, STATED)
    reg = section["offset_registration"]
    print(f"\nsim-cao2019: {reg['reason']}; truth {section['truth']}")
    assert reg["method"] == "pupil-model"
    assert reg["noise_source"] == "stated"
    assert reg["pupil_model_chi2_per_dof"] <= reg["chi2_per_dof_limit"]
    assert reg["stage_prior_stated"]  # sim-cao2019 states [stage] accuracy_um
    truth = section["truth"]
    assert truth["estimated_offset_error_rms_px"] == truth["pupil_model_offset_error_rms_px"]
    assert truth["estimated_offset_error_rms_px"] < 0.5 * truth["commanded_offset_error_rms_px"]


def test_unmodelled_trefoil_is_registered_model_free(trefoil):
    _, section = trefoil
    reg = section["offset_registration"]
    truth = section["truth"]
    print(f"\ntrefoil: {reg['reason']}; truth {truth}")
    assert reg["method"] == "model-free"
    assert reg["pupil_model_chi2_per_dof"] > 2 * reg["chi2_per_dof_limit"]
    assert reg["stage_prior_stated"] and reg["stage_prior_px"] == pytest.approx(0.006)
    commanded = truth["commanded_offset_error_rms_px"]
    assert truth["estimated_offset_error_rms_px"] < 1.1 * commanded
    assert truth["pupil_model_offset_error_rms_px"] > 2 * commanded
    error = np.array(reg["offset_error_px"])
    sigma = np.array(reg["offset_uncertainty_px"])
    true = np.array(truth["true_offsets_px"])
    commanded_px = np.array(section["commanded_offsets_px"])
    np.testing.assert_allclose(error, np.array(section["estimated_offsets_px"]) - commanded_px)
    assert np.all(np.abs(error + commanded_px - true) < 4 * sigma)


def test_report_warns_when_the_pupil_model_does_not_fit(trefoil):
    run, _ = trefoil
    html = write_report(run, procedures=BUILT_IN, renders=False).html.read_text(encoding="utf-8")
    assert "grid offset registration" in html
    assert "model-free" in html
    assert "the pupil model does not represent these data" in html


def test_forced_pupil_registration_keeps_the_pupil_model_and_flags_the_misfit(tmp_path):
    params = {**STATED, "registration": "pupil"}
    _, section = _run(tmp_path, "trefoil-pupil", True, params)
    reg = section["offset_registration"]
    assert reg["method"] == "pupil-model" and reg["outside_model"]
    assert reg["pupil_model_chi2_per_dof"] > reg["chi2_per_dof_limit"]
    assert "registration = pupil" in reg["reason"]


def test_relative_fluxes_come_from_the_collimator_read_back():
    steps = [SimpleNamespace(collimator={"intensity": v}) for v in (0.8, 0.82, 0.78)]
    flux, source = grid_relative_flux(steps)
    np.testing.assert_allclose(flux, np.array([0.8, 0.82, 0.78]) / 0.8)
    assert source == "collimator read-back intensity"
    flux, source = grid_relative_flux(steps + [SimpleNamespace(collimator={})])
    # bit-exact: the steady-lamp default is a constant: exact
    np.testing.assert_array_equal(flux, np.ones(4))
    assert source.startswith("steady lamp assumed")
