"""The S-curve's default algorithm is chosen by evidence: `epsf_model` when its pupil model fits
the reference grid to the noise, otherwise the model-free `resampling` with a warning that the
results and the report carry.

1. The choice rule on fitted selections: a trefoil grid (Noll 9, outside the base Noll set)
   with the order grown (reaches the noise) and with the family cut short (does not).
2. A reduced noise-off run of sim-cao2019 (inside the model family) with the noise stated:
   the keys, the stated-noise flag, the residual arrays and the report's blocks.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from procedures.scurve.choice import (
    EVIDENCE_SIGMA,
    FALLBACK_ALGORITHM,
    default_choice,
    scan_evidence,
)
from procedures.scurve.report import default_choice_blocks
from procedures.scurve.results import ScurveResults
from sim_backend.optics import OpticsSpec
from sim_backend.spot import PixelSpec, SpotRenderer, grid_images
from station.analysis.centroid import NoiseModel
from station.analysis.epsf import build_reference_epsf
from station.analysis.epsf_model import PupilOptics, fit_pupil_model
from station.analysis.epsf_order import reference_variance, select_model_order
from station.report.html import Note, Table
from station.runfile import Run
from tests.shipped import NOISE_OFF

NAMES = ["cog", "resampling", "epsf_model"]


@pytest.fixture(scope="module")
def trefoil_fits():
    rend = SpotRenderer(OpticsSpec(1.2, (600.0,), (1.0,), {4: 0.6, 9: 0.05}), PixelSpec(10.0, 0.81))
    imgs, dx, dy = grid_images(rend, 100, 100, (97, 97, 7, 7), 2e5)
    ref = build_reference_epsf(imgs, dx, dy)
    base = fit_pupil_model(ref, PupilOptics(1.2, 10.0))
    var = reference_variance(ref, NoiseModel(2.5, 2.0, 0.0), 10)
    grown = select_model_order(ref, base, var, candidates_noll=(9, 12), candidates_pixel=())
    short = select_model_order(ref, base, var, candidates_noll=(), candidates_pixel=())
    return grown, short


def test_model_at_the_noise_is_the_default(trefoil_fits):
    grown, _ = trefoil_fits
    name, choice = default_choice(NAMES, grown)
    assert name == "epsf_model"
    assert choice["fallback"] is False
    assert choice["scores"]["epsf_model_chi2_dof"] == pytest.approx(grown.chi2_dof)


def test_model_off_the_noise_falls_back_with_a_warning(trefoil_fits):
    _, short = trefoil_fits
    name, choice = default_choice(NAMES, short)
    assert name == FALLBACK_ALGORITHM == "resampling"
    assert choice["fallback"] is True
    assert "cannot represent" in choice["warning"]
    section = {
        "default_algorithm": name,
        "default_choice": choice,
        "epsf_model_fit": {"chi2_dof": 9.0},
    }
    blocks = default_choice_blocks(ScurveResults.from_json(section))
    assert any(isinstance(b, Note) and b.kind == "warn" for b in blocks)


def _scurves(shapes: dict[str, tuple[float, int]], n: int = 121, stage_px: float = 0.006):
    """Commanded-scored S-curves [n, 2] px: per algorithm ``(amplitude px, harmonic)`` of a sine
    of the phase, plus one stage error per position common to all (the same frames)."""
    rng = np.random.default_rng(3)
    phase = rng.uniform(-0.5, 0.5, (n, 2))
    stage = rng.normal(0.0, stage_px, (n, 2))
    return {k: a * np.sin(2 * np.pi * h * phase) + stage for k, (a, h) in shapes.items()}


def test_scan_evidence_replaces_a_clearly_worse_prior_and_keeps_the_warning(trefoil_fits):
    _, short = trefoil_fits
    prior, choice = default_choice(NAMES, short)  # resampling, with the model's warning
    scurves = _scurves({"cog": (0.04, 1), "resampling": (0.012, 1), "epsf_model": (0.003, 2)})
    name, chosen = scan_evidence(prior, choice, scurves)
    evidence = chosen["scan_evidence"]
    assert name == "epsf_model" and evidence["prior"] == "resampling"
    assert evidence["gain_over_prior_sigma"]["epsf_model"] > EVIDENCE_SIGMA
    assert evidence["gain_over_prior_sigma"]["cog"] < 0
    assert chosen["fallback"] is False and "cannot represent" in chosen["warning"]
    assert "epsf_model is the default" in chosen["warning"]


def test_scan_evidence_keeps_the_prior_when_the_scan_cannot_tell(trefoil_fits):
    grown, _ = trefoil_fits
    prior, choice = default_choice(NAMES, grown)  # epsf_model
    # S-curves of the same size and different shapes under a 0.006 px stage: a tie
    scurves = _scurves({"cog": (0.04, 1), "resampling": (0.002, 1), "epsf_model": (0.002, 2)})
    name, chosen = scan_evidence(prior, choice, scurves)
    assert name == "epsf_model" and chosen["reason"] == choice["reason"]
    assert chosen["scan_evidence"]["gain_over_prior_sigma"]["resampling"] < EVIDENCE_SIGMA


def test_without_epsf_model_the_first_algorithm():
    assert default_choice(["cog", "gauss"], None)[0] == "cog"


@pytest.fixture(scope="module")
def clean_run(sim_run):
    params = {
        "scan": "grid",
        "step_px": 0.25,
        "span_x_px": 1.0,
        "span_y_px": 0.5,
        "frames_per_position": 2,
        "reference.frames_per_position": 2,
        "dark_frames": 2,
        "algorithms": "resampling,epsf_model",
        "model_order": "grow",
        "read_noise_adu": 2.5,
        "gain_e_per_adu": 2.0,
    }
    run_dir = sim_run("sim-cao2019", "scurve", config_edits=NOISE_OFF, **params)
    section = json.loads((run_dir / "results.json").read_text())["scurve"]
    assert "error" not in section, section
    return section, Run.open(run_dir).load_array("scurve")


def test_in_family_run_keeps_epsf_model(clean_run):
    section, arrays = clean_run
    fit = section["epsf_model_fit"]
    print(f"\nin family: chi2/dof {fit['chi2_dof']:.3g}, terms {fit['noll']}")
    assert fit["noise"] == "stated"
    assert fit["reached_noise"] is True
    assert section["default_algorithm"] == "epsf_model"
    assert section["default_choice"]["fallback"] is False
    assert arrays["reference_residual"].shape == (28, 28)
    assert np.all(np.isfinite(arrays["reference_residual_sigma"]))
    blocks = default_choice_blocks(ScurveResults.from_json(section))
    assert not any(isinstance(b, Note) and b.kind == "warn" for b in blocks)
    assert any(isinstance(b, Table) for b in blocks)


def _figures_px(node, path=""):
    """Every number under a key ending in ``_px`` (px) or ``_px2`` (px^2), with its path."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _figures_px(value, f"{path}.{key}")
    elif isinstance(node, list):
        for k, value in enumerate(node):
            yield from _figures_px(value, f"{path}[{k}]")
    elif isinstance(node, float | int) and not isinstance(node, bool):
        leaf = path.rsplit(".", 1)[-1].split("[")[0]
        if leaf.endswith(("_px", "_px2")):
            yield path, float(node)


def test_reduced_grid_drops_the_unresolved_harmonics_and_holds_no_figure_above_a_pixel(
    clean_run,
):
    """The reduced grid (4 phases on x, 3 on y) cannot resolve harmonics 2 and 3: they are
    dropped with the reason, and no S-curve figure exceeds 1 px (with them kept, the offset was
    undetermined, ~2e7 px, and the scan's evidence switched the default on some CPUs)."""
    section, arrays = clean_run
    dropped = {d["term"]: d["reason"] for d in section["dropped_terms"]}
    assert set(dropped) == {f"harmonic {k} on {a}" for k in (2, 3) for a in "xy"}
    assert "3 distinct sub-pixel phases" in dropped["harmonic 2 on y"]
    assert "needs at least 5 distinct phases" in dropped["harmonic 2 on y"]
    figures = list(_figures_px(section))
    assert len(figures) > 40
    big = [(p, v) for p, v in figures if not abs(v) <= 1.0]
    assert not big, big
    for name in ("resampling", "epsf_model"):
        assert np.all(np.abs(arrays[f"err_{name}"]) < 1.0)
