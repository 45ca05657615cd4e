"""Compare two calibrations of one sensor: the change in every calibrated quantity against the
combined standard uncertainty of the two (they are independent measurements, so
``u_c = sqrt(u_a^2 + u_b^2)``). A change larger than ``k u_c`` (k = 2: about 95 %) is flagged:
the sensor, its mounting or the bench changed between the calibrations, or a stated
uncertainty is too small.

Inputs are `calibration.json` files or the distortion run directories that hold them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from station import integrity
from station.errors import RunFileDamaged, RunFileError
from station.files import index_path_of, index_root

CALIBRATION_FILE = "calibration.json"


@dataclass(frozen=True)
class Change:
    """One quantity in both calibrations."""

    name: str
    unit: str
    value_a: float
    value_b: float
    sigma_a: float
    sigma_b: float

    @property
    def change(self) -> float:
        return self.value_b - self.value_a

    @property
    def combined_sigma(self) -> float:
        return math.hypot(self.sigma_a, self.sigma_b)

    @property
    def z(self) -> float:
        s = self.combined_sigma
        return self.change / s if s > 0 else float("inf") if self.change else 0.0

    def to_dict(self, k: float) -> dict[str, Any]:
        return {
            "name": self.name,
            "unit": self.unit,
            "a": self.value_a,
            "b": self.value_b,
            "change": self.change,
            "sigma_a": self.sigma_a,
            "sigma_b": self.sigma_b,
            "combined_sigma": self.combined_sigma,
            "change_over_sigma": self.z,
            "changed": bool(abs(self.z) > k),
        }


def load_calibration(path: str | Path) -> dict[str, Any]:
    """A calibration.json, given as the file or as the run directory holding it."""
    path = Path(path)
    file = path / CALIBRATION_FILE if path.is_dir() else path
    root = index_root(file)
    rel = index_path_of(root, file) if root is not None else None
    recorded = root is not None and rel is not None and integrity.Index(root).record(rel)
    if not file.exists() and not recorded:
        raise RunFileError(
            f"{file}: no such file; give a calibration.json or a distortion run directory"
        )
    try:
        raw = integrity.read_checked(root, rel) if recorded else file.read_bytes()
        data = json.loads(raw.decode("utf-8"))
    except OSError as error:
        raise RunFileDamaged(file, f"unreadable ({error})", root) from None
    except (UnicodeDecodeError, ValueError) as error:
        raise RunFileDamaged(file, f"not a readable calibration ({error})", root) from None
    if not isinstance(data, dict) or "focal_mm" not in data or "model" not in data:
        raise RunFileError(f"{file}: not a calibration.json (no focal_mm / model)")
    try:  # every quantity compare reads has the JSON type it needs
        for change in _pairs(data, data):
            change.to_dict(2.0)
        data["model"].get("model")
    except (KeyError, TypeError, IndexError, ValueError, AttributeError) as error:
        problem = f"wrong types in a calibration ({type(error).__name__}: {error})"
        raise RunFileDamaged(file, problem, root) from None
    return data


def stated_uncertainties(cal: dict[str, Any]) -> tuple[float, list[float], str]:
    """(focal length mm, principal point px (x, y), what they are) of a calibration: the
    combined standard uncertainty u_c of its budgets, or, in a file written before the budgets,
    the fit's sigma."""
    split = cal.get("parameter_split", {})
    if "focal_uncertainty_mm" in split and "principal_point_uncertainty_px" in split:
        u_pp = split["principal_point_uncertainty_px"]
        return split["focal_uncertainty_mm"], u_pp, "combined standard uncertainty u_c"
    return cal["focal_sigma_mm"], cal["principal_point_sigma_px"], "fit sigma (no u_c stated)"


def _pairs(a: dict[str, Any], b: dict[str, Any]) -> list[Change]:
    """(name, unit, value a, value b, sigma a, sigma b) of every quantity both calibrate."""
    (fa, ppa, _), (fb, ppb, _) = stated_uncertainties(a), stated_uncertainties(b)
    rows = [("focal_length", "mm", a["focal_mm"], b["focal_mm"], fa, fb)]
    rows += [
        (f"principal_point_{axis}", "px", a["principal_point_px"][i], b["principal_point_px"][i])
        + (ppa[i], ppb[i])
        for i, axis in enumerate("xy")
    ]
    ma, mb = a["model"], b["model"]
    if "misalignment_deg" in ma and "misalignment_deg" in mb:
        rows += [
            (f"misalignment_{axis}", "deg", ma["misalignment_deg"][i], mb["misalignment_deg"][i])
            + (ma["misalignment_sigma_deg"][i], mb["misalignment_sigma_deg"][i])
            for i, axis in enumerate("uvw")
        ]
    if ma.get("model") == mb.get("model"):
        shared = [p for p in ma.get("params", {}) if p in mb.get("params", {})]
        rows += [
            (f"{ma['model']}.{p}", "model unit", ma["params"][p], mb["params"][p])
            + (ma["param_sigma"].get(p, float("nan")), mb["param_sigma"].get(p, float("nan")))
            for p in shared
            # focal length, principal point and misalignment are compared above
            if p not in ("focal_mm", "cx_px", "cy_px") and not p.startswith("m_")
        ]
    return [Change(*row) for row in rows]


def compare_calibrations(path_a: str | Path, path_b: str | Path, k: float = 2.0) -> dict[str, Any]:
    """Every calibrated quantity of A and B, its change and whether it exceeds ``k u_c``."""
    a, b = load_calibration(path_a), load_calibration(path_b)
    changes = [c.to_dict(k) for c in _pairs(a, b)]
    notes = []
    if a["model"].get("model") != b["model"].get("model"):
        notes.append(
            f"the camera models differ ({a['model'].get('model')} vs "
            f"{b['model'].get('model')}): their coefficients are not compared"
        )
    if a.get("config_hash") != b.get("config_hash"):
        notes.append("the bench configs differ (config_hash): check what changed on the bench")
    return {
        "a": str(path_a),
        "b": str(path_b),
        "k": k,
        "uncertainty": {"a": stated_uncertainties(a)[2], "b": stated_uncertainties(b)[2]},
        "changes": changes,
        "changed": [c["name"] for c in changes if c["changed"]],
        "notes": notes,
    }
