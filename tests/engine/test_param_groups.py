"""Parameter groups under a prefix, list parameters, plan/analysis stages, renamed names refused
and read from old runs through the one mapping (`procedures.renamed_params`)."""

from __future__ import annotations

import json

import pytest

from procedures import renamed_params
from procedures.base import Group, Param, ParamGroup, split_list_text
from procedures.engine import run_procedure
from station.errors import ConfigError, DeviceTimeout, RunFileError
from station.files import atomic_write_text
from station.runfile import Run

from .fakes import FakeBench
from .procs import ScanProcedure


def _no_run_here(value: str) -> list[str]:
    return ["no such run"] if value and value.endswith("missing") else []


class Grid(ParamGroup):
    run = Param("", run_of="fake-scan", preflight=_no_run_here, help="run directory")
    frames_per_position = Param(20, minimum=1, maximum=100, unit="frames")
    window_px = Param(7, minimum=3, maximum=31, unit="px", stage="analysis")


class Grouped(ScanProcedure):
    name = "grouped"
    reference = Group(Grid)
    radii_px = Param((300.0, 600.0), minimum=0.0, unit="px", stage="analysis")
    names = Param(("cog",), choices=("cog", "gauss"), min_items=1, stage="analysis")


def test_a_group_is_named_under_its_prefix_and_read_as_an_attribute():
    assert set(Grouped.params()) >= {
        "reference.run",
        "reference.frames_per_position",
        "reference.window_px",
    }
    proc = Grouped(**{"reference.frames_per_position": "3"}, n_points=2)
    assert proc.reference.frames_per_position == 3 and proc.reference.window_px == 7
    assert isinstance(proc.reference, Grid)
    assert proc.values()["reference.frames_per_position"] == 3
    with pytest.raises(AttributeError, match="fixed"):
        proc.reference = None
    with pytest.raises(AttributeError, match="fixed"):
        proc.reference.window_px = 5


def test_a_group_given_as_a_toml_table_is_the_same_as_dotted_keys():
    table = Grouped(reference={"frames_per_position": 4, "window_px": 9})
    dotted = Grouped(**{"reference.frames_per_position": 4, "reference.window_px": 9})
    assert table.values() == dotted.values()
    with pytest.raises(ConfigError, match=r"reference\.bogus: unknown parameter"):
        Grouped(reference={"bogus": 1})


def test_the_header_carries_the_new_keys_and_lists_as_arrays(tmp_path):
    proc = Grouped(n_points=2, **{"reference.frames_per_position": 3}, radii_px="100, 200")
    run_procedure(proc, FakeBench(), tmp_path / "run")
    params = Run.open(tmp_path / "run").params
    assert params["reference.frames_per_position"] == {"value": 3, "unit": "frames"}
    assert params["radii_px"] == {"value": [100.0, 200.0], "unit": "px"}
    assert Grouped.from_param_values(params).values() == proc.values()


def test_list_parameters_take_arrays_and_comma_lists_parsed_once():
    assert split_list_text(" a, b,,c ") == ["a", "b", "c"]
    assert Grouped(radii_px=[1, 2.5]).radii_px == (1.0, 2.5)
    assert Grouped(radii_px="1,2.5").radii_px == (1.0, 2.5)
    assert Grouped(names="gauss,cog").names == ("gauss", "cog")
    assert Grouped.radii_px.describe()["default"] == [300.0, 600.0]
    assert Grouped.radii_px.describe()["type"] == "list of float"


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"radii_px": "1,x"}, "radii_px: item 2: expected float, got 'x'"),
        ({"radii_px": [1.0, -2.0]}, "radii_px: -2.0 px is below the minimum 0.0 px"),
        ({"radii_px": 3.0}, "radii_px: expected a list (TOML array or comma list), got 3.0"),
        ({"names": "cog,median"}, "names: 'median' is not one of ['cog', 'gauss']"),
        ({"names": ""}, "names: give at least 1 item(s), got 0"),
        ({"reference.frames_per_position": 0}, "reference.frames_per_position: 0 frames is below"),
    ],
)
def test_list_and_group_values_are_refused_with_the_key_named(values, message):
    with pytest.raises(ConfigError) as info:
        Grouped(**values)
    assert any(problem.startswith(message) for problem in info.value.problems), info.value


def test_param_declarations_are_checked():
    with pytest.raises(TypeError, match="empty list names its `item` type"):
        Param([])
    assert Param([], item=float).default == ()
    with pytest.raises(TypeError):
        Param([1, "a"])
    with pytest.raises(TypeError, match="stage"):
        Param(1, stage="later")
    assert Grid.window_px.describe()["stage"] == "analysis"
    assert Grid.frames_per_position.stage == "plan"


def test_a_check_is_declared_by_the_procedure_not_named_by_the_runner():
    class Checked(ScanProcedure):
        name = "checked"
        algorithm = Param("cog", check=lambda v: [] if v != "bad" else [f"unknown {v!r}"])

    with pytest.raises(ConfigError, match="algorithm: unknown 'bad'"):
        Checked(algorithm="bad")


def test_a_run_parameter_is_resolved_and_preflight_checks_its_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    proc = Grouped(**{"reference.run": "sub/run"})
    assert proc.reference.run == str(tmp_path / "sub" / "run")
    assert proc.preflight() == []
    assert Grouped().reference.run == ""  # empty stays empty
    assert Grouped(**{"reference.run": "missing"}).preflight() == ["reference.run: no such run"]


# --------------------------------------------------------------- renamed parameters

OLD_NAMES = {"reference_frames": "reference.frames_per_position", "window": "reference.window_px"}


@pytest.fixture
def renamed(monkeypatch):
    """The mapping of renamed parameters, with an entry for the test procedure."""
    monkeypatch.setitem(renamed_params.RENAMED_PARAMS, "grouped", OLD_NAMES)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        (
            {"reference_frames": 3},
            "reference_frames: renamed to reference.frames_per_position "
            '(docs/run-format.md, "Parameter names"); write reference.frames_per_position=VALUE',
        ),
        ({"window": "5"}, "window: renamed to reference.window_px"),
    ],
)
def test_an_old_name_is_refused_naming_the_new_key(renamed, values, message):
    with pytest.raises(ConfigError) as info:
        Grouped(**values)
    assert any(problem.startswith(message) for problem in info.value.problems), info.value


def test_an_old_run_header_is_read_through_the_mapping(renamed):
    stored = {
        "n_points": {"value": 2, "unit": "points"},
        "reference_frames": {"value": 3, "unit": "frames"},
        "window": {"value": 9, "unit": "px"},
        "radii_px": {"value": "100,200", "unit": "px"},  # a list stored as a comma string
    }
    proc = Grouped.from_param_values(stored)
    assert proc.reference.frames_per_position == 3 and proc.reference.window_px == 9
    assert proc.radii_px == (100.0, 200.0)
    assert proc.param_values()["radii_px"]["value"] == [100.0, 200.0]


def test_an_old_run_is_resumed_through_the_mapping(renamed, tmp_path):
    """A failed run whose header has the old names (and a list as a comma string) resumes: the
    engine compares the mapped params."""
    run_dir = tmp_path / "run"
    bench = FakeBench()
    bench.stage.fail_at_step[4] = DeviceTimeout("stage", "not on target after 5 s")
    proc = Grouped(n_points=5, **{"reference.frames_per_position": 3})
    assert run_procedure(proc, bench, run_dir).status == "failed"
    header = json.loads((run_dir / "run.json").read_text())
    params = header["params"]
    params["reference_frames"] = params.pop("reference.frames_per_position")
    params["radii_px"] = {"value": "300,600", "unit": "px"}
    atomic_write_text(run_dir / "run.json", json.dumps(header))  # recorded in the index
    again = Grouped.from_param_values(Run.open(run_dir).params)
    assert again.values() == proc.values()
    with pytest.raises(RunFileError, match="was run with params"):  # mapped, still compared
        run_procedure(Grouped(n_points=5), FakeBench(), run_dir, resume=True)
    assert run_procedure(again, FakeBench(), run_dir, resume=True).status == "success"
