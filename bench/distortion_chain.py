"""Benchmark: the full distortion chain (simulated frames, default 21 x 21 grid, 20-frame
averages, the default centroid) on several sensors and seeds, scored against the truth.

For each config and seed (`[sim] seed` changed through `load_config_dict`) one `distortion` run;
the table gives the focal-length error (um) and its reported sigma, the principal-point error
(px) and its reported sigma, the held-out RMS (px) and the angular-distance ratio (eq. 13,
calibrated / classic). The summary per config checks the reported standard errors: the RMS of
error / sigma over seeds and coordinates should be near 1 (with n samples its own scatter is about
1 / sqrt(2 n)).

The lens benches outside the Brown model (issue 11: ``--configs
lens-ftheta,lens-radial,lens-decentred,lens-map``) are scored with the stated uncertainty (the
budget's u_c, model selection included) and the principal point's identification: the summary
counts the runs whose focal length and principal point lie within 3 u_c of the truth (the axis
point), and those whose principal point is reported as not identified. ``--prior-arcsec S``
plays the theodolite: it passes the config's true mounting (``[sim.geometry]
mounting_misalignment_deg``) with S arcsec as ``-p mounting_prior``; with ``--prior-draw`` the
theodolite also errs, by a normal draw of S arcsec per angle (keyed by the seed), so that the
principal point's coverage tests the prior's stated sigma too.

Run: ``.venv/bin/python bench/distortion_chain.py [--seeds 3] [--first-seed 1000]
[--configs he2011,wide25,fieldpsf] [--prior-arcsec 5] [--keep DIR] [-p key=value ...]``.
About 1 min per run on 2 cores (fieldpsf: about 2.5 min, more with field references). Prints the
table and one JSON line. ``--keep DIR`` keeps the run directories (for `station analyze` or a
look at the residuals).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from procedures.distortion.results import read_section
from station.app.runner import run_single
from station.config import load_config_dict

CONFIGS = Path(__file__).resolve().parents[1] / "station" / "configs"


def run_once(
    config_name: str,
    seed: int,
    params: dict,
    out: Path,
    prior_arcsec: float | None = None,
    prior_draw: bool = False,
) -> dict:
    data = tomllib.loads((CONFIGS / f"sim-{config_name}.toml").read_text())
    data["sim"]["seed"] = seed
    config = load_config_dict(data, f"sim-{config_name} seed {seed}", base_dir=CONFIGS)
    if prior_arcsec is not None:
        attitude = np.array(config.sim.geometry.mounting_misalignment_deg)
        if prior_draw:
            attitude += np.random.default_rng(seed).normal(0.0, prior_arcsec / 3600.0, 3)
        u, v, w = (float(a) for a in attitude)
        params = dict(params, mounting_prior=f"{u!r},{v!r},{w!r};{prior_arcsec}")
    started = time.monotonic()
    run_dir = run_single(
        "distortion",
        config,
        out,
        params,
        name=f"{config_name}-{seed}",
        progress_mode="quiet",
        report=False,
    )
    results = json.loads((run_dir / "results.json").read_text())
    section = read_section(results)
    if section is None or section.truth is None:
        raise RuntimeError(
            f"{run_dir}: no distortion results with the simulator's truth "
            "(the analysis failed: see its results.json)"
        )
    truth = section.truth
    return {
        "config": config_name,
        "seed": seed,
        "model": section.model,
        "focal_error_um": truth.focal_error_um,
        "focal_sigma_um": section.focal_sigma_mm * 1e3,
        "pp_error_px": truth.principal_point_error_px,
        "pp_sigma_px": section.principal_point_sigma_px,
        "pp_identified": section.principal_point_identified,
        "focal_u_um": section.focal_uncertainty_mm * 1e3,
        "pp_u_px": section.principal_point_uncertainty_px,
        "focal_z_u": truth.focal_error_uncertainties,
        "pp_z_u": truth.principal_point_error_uncertainties,
        "holdout_rms_px": section.holdout_rms_px,
        "angular_ratio": section.angular_distance_calibrated_rad
        / section.angular_distance_classic_rad,
        "seconds": time.monotonic() - started,
    }


def summary(rows: list[dict]) -> dict:
    """RMS of error / sigma (focal; principal point over both coordinates) and worst figures."""
    z_f = np.array([r["focal_error_um"] / r["focal_sigma_um"] for r in rows])
    z_pp = np.array([np.divide(r["pp_error_px"], r["pp_sigma_px"]) for r in rows]).ravel()
    return {
        "runs": len(rows),
        "focal_z_rms": float(np.sqrt(np.mean(z_f**2))),
        "pp_z_rms": float(np.sqrt(np.mean(z_pp**2))),
        "max_abs_focal_error_um": float(np.max(np.abs([r["focal_error_um"] for r in rows]))),
        "max_abs_pp_error_px": float(np.max(np.abs([r["pp_error_px"] for r in rows]))),
        "max_pp_sigma_px": float(np.max([r["pp_sigma_px"] for r in rows])),
        "max_holdout_rms_px": float(np.max([r["holdout_rms_px"] for r in rows])),
        "max_angular_ratio": float(np.max([r["angular_ratio"] for r in rows])),
        "focal_within_3u": int(sum(abs(r["focal_z_u"]) <= 3.0 for r in rows)),
        "pp_identified": int(sum(r["pp_identified"] for r in rows)),
        "pp_identified_within_3u": int(
            sum(r["pp_identified"] and max(np.abs(r["pp_z_u"])) <= 3.0 for r in rows)
        ),
        "pp_not_identified": int(sum(not r["pp_identified"] for r in rows)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=1000, help="seeds from this one on")
    parser.add_argument("--configs", default="he2011,wide25,fieldpsf")
    parser.add_argument(
        "--prior-arcsec",
        type=float,
        default=None,
        help="mounting prior: the config's true mounting with this uncertainty (arcsec)",
    )
    parser.add_argument(
        "--prior-draw",
        action="store_true",
        help="the prior errs by a normal draw of --prior-arcsec per angle (seeded)",
    )
    parser.add_argument("-p", action="append", default=[], help="procedure parameter key=value")
    parser.add_argument(
        "--keep", type=Path, default=None, help="keep the run directories here (reanalysis)"
    )
    args = parser.parse_args()
    params = dict(item.split("=", 1) for item in args.p)
    rows = []
    header = (
        f"{'config':9s} {'seed':>5s} {'model':12s} {'f err um':>9s} {'f sig':>7s} "
        f"{'pp err x':>9s} {'pp err y':>9s} {'pp sig':>7s} {'holdout':>8s} {'ang ratio':>10s} "
        f"{'f z(u)':>7s} {'pp z(u)':>7s} {'pp id':>5s}"
    )
    print(header)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        for name in args.configs.split(","):
            for k in range(args.seeds):
                row = run_once(
                    name, args.first_seed + k, params, out, args.prior_arcsec, args.prior_draw
                )
                rows.append(row)
                ex, ey = row["pp_error_px"]
                identified = "yes" if row["pp_identified"] else "no"
                print(
                    f"{name:9s} {row['seed']:5d} {row['model']:12s} {row['focal_error_um']:+9.3f} "
                    f"{row['focal_sigma_um']:7.3f} {ex:+9.3f} {ey:+9.3f} "
                    f"{max(row['pp_sigma_px']):7.3f} {row['holdout_rms_px']:8.4f} "
                    f"{row['angular_ratio']:10.4f} {row['focal_z_u']:+7.2f} "
                    f"{max(np.abs(row['pp_z_u'])):7.2f} {identified:>5s}",
                    flush=True,
                )
    per_config = {
        name: summary([r for r in rows if r["config"] == name]) for name in args.configs.split(",")
    }
    for name, s in per_config.items():
        print(
            f"{name}: focal z RMS {s['focal_z_rms']:.2f}, principal-point z RMS "
            f"{s['pp_z_rms']:.2f} over {s['runs']} seeds; f within 3 u_c: "
            f"{s['focal_within_3u']}/{s['runs']}; pp identified {s['pp_identified']} (within "
            f"3 u_c: {s['pp_identified_within_3u']}), not identified {s['pp_not_identified']}"
        )
    print(
        json.dumps(
            {
                "bench": "distortion_chain",
                "params": params,
                "prior_arcsec": args.prior_arcsec,
                "prior_draw": args.prior_draw,
                "rows": rows,
                "summary": per_config,
            }
        )
    )


if __name__ == "__main__":
    main()
