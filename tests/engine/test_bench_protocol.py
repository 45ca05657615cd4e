"""The `Bench` Protocol plans and the engine are typed against: the assembly satisfies it, and it
declares what the built-in plans read from a bench."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import pytest

from procedures.bench_protocol import Bench
from station.app.bench import Bench as AssembledBench
from station.app.bench import open_bench
from station.app.bench_config import load_bench_config

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL_METHODS = [
    name
    for name, member in vars(Bench).items()
    if inspect.isfunction(member) and not name.startswith("_")
]


@pytest.mark.parametrize("config_name", ["sim-cao2019", "sim-he2011"])
def test_an_opened_simulated_bench_is_a_bench(config_name):
    config = load_bench_config(ROOT / "station" / "configs" / f"{config_name}.toml")
    with open_bench(config, connect=False) as bench:
        assert isinstance(bench, Bench)
        assert bench.mount == config.bench.mount


def test_something_without_the_geometry_is_not_a_bench():
    class EngineOnly:
        stage = collimator = camera = config = mount = None
        move_timeout_s = ready_timeout_s = settle_s = 1.0

        def begin_step(self, index): ...

    assert not isinstance(EngineOnly(), Bench)


@pytest.mark.parametrize("name", PROTOCOL_METHODS)
def test_the_assemblys_methods_take_the_protocols_parameters(name):
    declared = inspect.signature(getattr(Bench, name)).parameters
    assembled = inspect.signature(getattr(AssembledBench, name)).parameters
    assert [(p.name, p.default) for p in assembled.values()] == [
        (p.name, p.default) for p in declared.values()
    ]


def test_the_protocol_declares_every_bench_member_a_plan_reads():
    """Every ``bench.NAME`` in procedures/ and examples/ is a member of the Protocol."""
    members = set(PROTOCOL_METHODS) | set(Bench.__annotations__)
    used: set[str] = set()
    for folder in ("procedures", "examples"):
        for path in (ROOT / folder).rglob("*.py"):
            used |= set(re.findall(r"\bbench\.([a-z_]+)\b", path.read_text(encoding="utf-8")))
    # `bench.mount` etc. in messages and hints name the config key, not the object's member
    assert {"pose_for_pixel", "spot_offset_pose", "predicted_pixel", "camera"} <= used
    assert used - members <= {"get"}  # budgets.py: `header["bench"].get(...)`, a JSON dict
