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
from collections.abc import Callable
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


@dataclass(frozen=True)
class Calibrated:
    """One calibrated quantity of a calibration file: value and standard uncertainty in `unit`."""

    name: str
    unit: str
    value: float
    sigma: float


@dataclass(frozen=True)
class CalibrationFigures:
    """What a procedure reads from its calibration file for a comparison: the quantities, what
    their sigmas are (`uncertainty`), the model they belong to and the bench config's hash."""

    quantities: list[Calibrated]
    uncertainty: str
    model: str | None
    config_hash: str | None


# ``read(calibration)``: a procedure's reader of its calibration.json (handed in by station.app);
# raises KeyError, TypeError, IndexError, ValueError or AttributeError on a file of wrong types.
CalibrationReader = Callable[[dict[str, Any]], CalibrationFigures]


def load_calibration(path: str | Path, read: CalibrationReader) -> CalibrationFigures:
    """The figures `read` takes from a calibration.json, given as the file or as the run
    directory holding it."""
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
        figures = read(data)
        for change in _pairs(figures, figures):
            change.to_dict(2.0)
    except (KeyError, TypeError, IndexError, ValueError, AttributeError) as error:
        problem = f"wrong types in a calibration ({type(error).__name__}: {error})"
        raise RunFileDamaged(file, problem, root) from None
    return figures


def _pairs(a: CalibrationFigures, b: CalibrationFigures) -> list[Change]:
    """Every quantity both calibrate, in A's order."""
    in_b = {q.name: q for q in b.quantities}
    return [
        Change(q.name, q.unit, q.value, in_b[q.name].value, q.sigma, in_b[q.name].sigma)
        for q in a.quantities
        if q.name in in_b
    ]


def compare_calibrations(
    path_a: str | Path, path_b: str | Path, read: CalibrationReader, k: float = 2.0
) -> dict[str, Any]:
    """Every calibrated quantity of A and B, its change and whether it exceeds ``k u_c``.

    `read` is the calibrating procedure's reader of its calibration file (from station.app).
    """
    a, b = load_calibration(path_a, read), load_calibration(path_b, read)
    changes = [c.to_dict(k) for c in _pairs(a, b)]
    notes = []
    if a.model != b.model:
        notes.append(
            f"the camera models differ ({a.model} vs {b.model}): their coefficients are not "
            "compared"
        )
    if a.config_hash != b.config_hash:
        notes.append("the bench configs differ (config_hash): check what changed on the bench")
    return {
        "a": str(path_a),
        "b": str(path_b),
        "k": k,
        "uncertainty": {"a": a.uncertainty, "b": b.uncertainty},
        "changes": changes,
        "changed": [c["name"] for c in changes if c["changed"]],
        "notes": notes,
    }
