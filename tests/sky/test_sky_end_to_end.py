"""The whole path on the small sky bench: `station sim sky` frames -> `station sky` against a
reduced distortion calibration, scored with the truth; the folder is left untouched, frames
with too few stars or no catalog pattern are skipped with a reason, and the report shows the
three residual figures."""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from drivers.camera_files import load_frame
from station.analysis.metrics import rotation_angle_rad
from station.app.sky_check import run_sky


def _digest(folder: Path) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _with_bad_frames(frames: Path, dest: Path) -> Path:
    """A copy of `frames` with two more sky rows: a blank frame (a dark: < 4 stars) and a
    frame of 30 Gaussian stars at random places (no catalog pattern)."""
    shutil.copytree(frames, dest)
    rows = list(csv.DictReader((dest / "frames.csv").open()))
    dark_row = next(r for r in rows if r["role"] == "dark")
    sky_row = next(r for r in rows if r["role"] == "sky")
    dark = load_frame(dest / dark_row["file"])
    rng = np.random.default_rng(21)
    yy, xx = np.mgrid[0 : dark.shape[0], 0 : dark.shape[1]]
    fake = dark.astype(float)
    for x, y in rng.uniform(20, dark.shape[1] - 20, (30, 2)):
        fake += 2500.0 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.0**2))
    np.save(dest / "sky" / "blank.npy", dark)
    np.save(dest / "sky" / "random.npy", np.clip(fake, 0, 4095).astype(np.uint16))
    with (dest / "frames.csv").open("a", newline="") as stream:
        writer = csv.writer(stream)
        for name in ("blank", "random"):
            writer.writerow([f"sky/{name}.npy", "sky", sky_row["time_utc"],
                             sky_row["exposure_ms"], "false"])  # fmt: skip
    return dest


@pytest.fixture(scope="module")
def sky_run(sky_calibration, sky_frames, db_cache, tmp_path_factory):
    folder = _with_bad_frames(sky_frames, tmp_path_factory.mktemp("sky-input") / "frames")
    before = _digest(folder)
    out = tmp_path_factory.mktemp("sky-run") / "sky"
    outcome = run_sky(folder, sky_calibration, out, truth=folder / "truth.json",
                      cache_dir=db_cache)  # fmt: skip
    assert _digest(folder) == before, "station sky wrote into the frames folder"
    return outcome


@pytest.mark.timeout(240)
def test_sky_check_scores_three_lines_against_the_floor(sky_run):
    assert sky_run.analysis_error is None
    results = json.loads((sky_run.run_dir / "results.json").read_text())["sky"]
    header = json.loads((sky_run.run_dir / "run.json").read_text())
    assert header["procedure"]["name"] == "sky"
    assert results["images"] == 6
    skipped = {Path(s["file"]).stem: s["reason"] for s in results["skipped"]}
    assert set(skipped) == {"blank", "random"}, skipped
    assert "usable stars" in skipped["blank"]
    assert "could not identify" in skipped["random"]
    assert results["identified"] == 4  # every simulated frame
    rms = results["residual_rms_arcsec"]
    floor = results["truth"]["residual_rms_arcsec"]["true_lens"]
    assert floor > 0
    assert rms["calibrated"] <= 1.2 * floor, (rms, floor)
    assert rms["calibrated"] <= rms["self_calibrated"], rms
    assert rms["classic"] > 5 * rms["calibrated"]
    eq13 = results["eq13_rad"]
    assert eq13["calibrated"] / eq13["classic"] <= 1 / 20
    for line in ("calibrated", "classic", "self_calibrated"):
        assert set(results["eq14_j"][line]) == {"signed", "absolute"}
    # coverage of ~400 residual components: 0.68 +- 4 sigma of a binomial (0.023)
    assert 0.58 <= results["coverage_within_1_sigma"] <= 0.78
    sigma = results["attitude_sigma_arcsec"]["calibrated"]
    assert 0 < sigma["cross_boresight_arcsec"] < sigma["roll_arcsec"]
    # the calibrated attitude against the true one (platform frame): within 4 stated sigma
    error = results["truth"]["attitude_error_rms_arcsec"]["calibrated"]
    assert error["cross_boresight"] <= 4 * sigma["cross_boresight_arcsec"] + 1.0
    assert results["saturated_stars"] >= 0
    assert "not applied" in results["places"]["aberration"]
    assert "not corrected" in results["places"]["refraction"]
    report = sky_run.run_dir / "report"
    for name in ("sky_residual_field", "sky_residual_mag_radius", "sky_residual_histogram"):
        assert (report / f"{name}.png").stat().st_size > 1000
    html = (report / "index.html").read_text()
    assert "beats the sky" in html


@pytest.mark.timeout(120)
def test_exported_camera_model_solves_sky_frames_in_tetra3rs(sky_calibration, sky_frames, db_cache):
    """calibration.json's tetra3rs export, used by tetra3rs alone (its own centroids)."""
    import tetra3rs

    from procedures.sky.calibration import tetra3_camera
    from procedures.sky.catalog import solver_database
    from station.analysis.tetra3_export import Tetra3Export

    data = json.loads((sky_calibration / "calibration.json").read_text())
    export = Tetra3Export.from_dict(data["tetra3rs"])
    fit = export.fit
    assert fit[f"{fit['chosen']}_forward"]["rms_px"] < 0.01
    camera = tetra3_camera(export)
    db, _, _ = solver_database(22.0, 18.0, 6.5, db_cache)
    truth = json.loads((sky_frames / "truth.json").read_text())
    for frame in truth["frames"][:2]:
        image = load_frame(sky_frames / frame["file"])
        found = tetra3rs.extract_centroids(image.astype(np.float32), sigma_threshold=5.0)
        solve = db.solve_from_centroids(found.centroids, camera_model=camera)
        assert solve, solve.status
        assert solve.num_matches >= 30
        assert solve.rmse_arcsec < 30.0
        true = np.asarray(frame["rotation_matrix"])  # ICRS -> camera (tetra3rs frame)
        delta = np.asarray(solve.rotation_matrix_icrs_to_camera) @ true.T
        angle_deg = np.degrees(rotation_angle_rad(delta))
        assert angle_deg < 0.5  # the fitted split's sensor frame, not the true one


@pytest.mark.timeout(240)
def test_aberrated_frames_are_corrected_as_real_frames(sky_calibration, db_cache, tmp_path):
    """Frames rendered at apparent places (`[sim.sky] aberration = true`): corrected (as every
    real frame is), the calibrated residual stays at the floor; read as catalog places (the
    marker flipped), the differential aberration across the field adds to it."""
    from station.app.sky_frames import write_sky_frames
    from station.config import load_config_text

    config_file = Path(__file__).resolve().parents[2] / "station" / "configs" / "sim-sky-small.toml"
    text = config_file.read_text().replace("[sim.sky]\n", "[sim.sky]\naberration = true\n", 1)
    frames = tmp_path / "aberrated"
    write_sky_frames(load_config_text(text, "sim-sky-small-aberrated.toml"), 4, frames)
    corrected = run_sky(frames, sky_calibration, tmp_path / "corrected", report=False,
                        truth=frames / "truth.json", cache_dir=db_cache)  # fmt: skip
    flipped = tmp_path / "flipped"
    shutil.copytree(frames, flipped)
    csv_path = flipped / "frames.csv"
    csv_path.write_text(csv_path.read_text().replace(",true\n", ",false\n"))
    for fits_file in (flipped / "sky").glob("*.fits"):
        from astropy.io import fits

        with fits.open(fits_file, mode="update") as hdus:
            hdus[1].header["ABERRAT"] = False
    uncorrected = run_sky(flipped, sky_calibration, tmp_path / "uncorrected", report=False,
                          cache_dir=db_cache)  # fmt: skip
    good = json.loads((corrected.run_dir / "results.json").read_text())["sky"]
    bad = json.loads((uncorrected.run_dir / "results.json").read_text())["sky"]
    assert good["places"]["aberration"].startswith("corrected")
    assert bad["places"]["aberration"].startswith("not applied")
    floor = good["truth"]["residual_rms_arcsec"]["true_lens"]
    assert good["all_frames"]["calibrated"]["rms"] <= 1.2 * floor
    assert good["all_frames"]["calibrated"]["rms"] < bad["all_frames"]["calibrated"]["rms"]
