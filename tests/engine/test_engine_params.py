"""Procedure parameters: types, limits, choices, header entries with units."""

from __future__ import annotations

import pytest

from procedures.base import Param, Procedure
from procedures.engine import run_procedure
from station.errors import ConfigError
from station.runfile import Run

from .fakes import FakeBench
from .procs import ScanProcedure


class Modes(Procedure):
    name = "modes"
    algorithm = Param("cog", choices=["cog", "gauss", "resample"], help="centroid algorithm")
    use_dark = Param(True, help="subtract a dark")

    def plan(self, bench):
        yield from ()

    def analyze(self, run):
        return {}


def test_defaults_and_values():
    proc = ScanProcedure()
    assert proc.n_points == 6 and proc.spacing_mm == 0.05
    assert isinstance(ScanProcedure.n_points, Param)  # on the class: the Param itself
    assert ScanProcedure.n_points.describe()["unit"] == "points"
    assert set(ScanProcedure.params()) == {"n_points", "frames", "spacing_mm", "x_start_mm"}


def test_limits_enforced_with_every_problem_listed():
    with pytest.raises(ConfigError) as info:
        ScanProcedure(n_points=0, frames=21, spacing_mm=-0.1)
    problems = info.value.problems
    assert len(problems) == 3
    assert any(p.startswith("n_points: 0 points is below the minimum 1") for p in problems)
    assert any(p.startswith("frames: 21 frames is above the maximum 20") for p in problems)
    assert any(p.startswith("spacing_mm:") for p in problems)


def test_types_unknown_names_and_string_values():
    with pytest.raises(ConfigError, match="n_points: expected an integer"):
        ScanProcedure(n_points=2.5)
    with pytest.raises(ConfigError, match="bogus: unknown parameter"):
        ScanProcedure(bogus=1)
    with pytest.raises(ConfigError, match="expected a number"):
        ScanProcedure(spacing_mm=True)
    proc = ScanProcedure(n_points="7", spacing_mm="0.1", frames=2.0)
    assert (proc.n_points, proc.spacing_mm, proc.frames) == (7, 0.1, 2)
    assert isinstance(ScanProcedure(spacing_mm=0).spacing_mm, float)


def test_choices_and_bools():
    assert Modes(algorithm="gauss", use_dark="no").values() == {
        "algorithm": "gauss",
        "use_dark": False,
    }
    with pytest.raises(ConfigError, match="'median' is not one of"):
        Modes(algorithm="median")
    with pytest.raises(ConfigError, match="true/false"):
        Modes(use_dark="maybe")


def test_params_are_fixed_and_defaults_validated():
    proc = ScanProcedure()
    with pytest.raises(AttributeError, match="fixed"):
        proc.n_points = 3
    with pytest.raises(TypeError):
        Param(0, minimum=1)
    with pytest.raises(TypeError):
        Param({"a": 1})


def test_header_holds_params_with_units(tmp_path):
    run_procedure(ScanProcedure(n_points=2, spacing_mm=0.1), FakeBench(), tmp_path / "run")
    header = Run.open(tmp_path / "run").header
    assert header["params"] == {
        "n_points": {"value": 2, "unit": "points"},
        "frames": {"value": 3, "unit": "frames"},
        "spacing_mm": {"value": 0.1, "unit": "mm"},
        "x_start_mm": {"value": -0.1, "unit": "mm"},
    }
    assert header["procedure"]["name"] == "fake-scan"
    rebuilt = ScanProcedure.from_param_values(header["params"])
    assert rebuilt.values() == ScanProcedure(n_points=2, spacing_mm=0.1).values()
