"""Procedure parameters on the command line: `station analyze RUN -p` overrides analysis
parameters (recorded in the results) and refuses plan ones; list values; old names refused."""

from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import pytest

from .conftest import CAO, station

OWN_PROCEDURE = textwrap.dedent(
    """
    import numpy as np

    from procedures.base import Param, Procedure
    from procedures.steps import Acquire
    from station.devices import Roi


    class Darks(Procedure):
        name = "param-darks"
        blocks = Param(2, minimum=1, maximum=10, help="dark blocks")
        frames = Param(3, minimum=2, maximum=10, unit="frames")
        scale = Param(1.0, minimum=0.0, stage="analysis", help="factor on the mean level")
        quantiles = Param((0.5,), minimum=0.0, maximum=1.0, stage="analysis")

        def plan(self, bench):
            roi = Roi(0, 0, 8, 8)
            for block in range(self.blocks):
                yield Acquire(f"dark {block}", pose=None, frames=self.frames,
                              shutter_open=False, roi=roi, meta={"role": "dark"})

        def analyze(self, run):
            frames = np.concatenate([step.frames for step in run.steps()]).astype(float)
            return {
                "level_adu": self.scale * float(frames.mean()),
                "quantiles_adu": [float(np.quantile(frames, q)) for q in self.quantiles],
            }
    """
)


@pytest.fixture(scope="module")
def own_run(tmp_path_factory) -> tuple[Path, Path]:
    """(procedure file, a finished run of it on the simulated Cao bench)."""
    folder = tmp_path_factory.mktemp("own")
    source = folder / "darks.py"
    source.write_text(OWN_PROCEDURE)
    result = station(
        "run", source, "--config", CAO, "--out", folder / "runs", "--name", "darks",
        "--progress", "quiet", "--no-report",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return source, folder / "runs" / "darks"


def _copy(run_dir: Path, tmp_path: Path) -> Path:
    copy = tmp_path / run_dir.name
    shutil.copytree(run_dir, copy)
    return copy


def _section(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())["param-darks"]


def test_analyze_overrides_an_analysis_parameter_and_records_it(own_run, tmp_path):
    source, original = own_run
    run_dir = _copy(original, tmp_path)
    before = _section(run_dir)
    assert "analysis_overrides" not in before
    result = station(
        "analyze", run_dir, "--procedure", source, "--no-report",
        "-p", "scale=2", "-p", "quantiles=0.25,0.75",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    after = _section(run_dir)
    assert after["level_adu"] == pytest.approx(2 * before["level_adu"], rel=1e-12)
    assert len(after["quantiles_adu"]) == 2
    assert after["analysis_overrides"] == {
        "scale": {"value": 2.0, "run_value": 1.0},
        "quantiles": {"value": [0.25, 0.75], "run_value": [0.5]},
    }
    # the run's own parameters are unchanged: a plain analyze computes from them again
    assert json.loads((run_dir / "run.json").read_text())["params"]["scale"]["value"] == 1.0
    assert station("analyze", run_dir, "--procedure", source, "--no-report").exit_code == 0
    assert _section(run_dir) == before


@pytest.mark.parametrize(
    ("param", "message"),
    [
        (
            "frames=5",
            "frames: a plan parameter of param-darks (it changes what is acquired); start a "
            "new run with -p frames=VALUE, or override an analysis parameter (scale, quantiles)",
        ),
        ("scale=-1", "scale: -1.0 is below the minimum 0.0"),
        ("quantiles=0.5,x", "quantiles: item 2: expected float, got 'x'"),
        ("nope=1", "nope: unknown parameter of param-darks"),
    ],
)
def test_analyze_refuses_with_a_typed_error(own_run, tmp_path, param, message):
    source, original = own_run
    run_dir = _copy(original, tmp_path)
    before = (run_dir / "results.json").read_text()
    result = station("analyze", run_dir, "--procedure", source, "--no-report", "-p", param)
    assert result.exit_code == 2, result.output
    assert message in result.stderr
    assert "Traceback" not in result.output
    assert (run_dir / "results.json").read_text() == before


def test_procedures_marks_the_analysis_parameters():
    result = station("procedures")
    assert result.exit_code == 0, result.output
    assert "(analysis): `station analyze RUN -p KEY=VALUE` may change it" in result.output


def test_toml_params_of_a_built_in_procedure_are_lists_and_tables():
    """A config's parameters (TOML): arrays for lists, a `[reference]` table or dotted keys for
    the group; the same procedure as the CLI's text values; an old name is refused."""
    import tomllib

    from procedures.registry import PROCEDURES
    from station.errors import ConfigError

    scurve = PROCEDURES["scurve"]
    text = 'algorithms = ["cog", "gauss"]\ndark_frames = 2\n[reference]\nframes_per_position = 3\n'
    from_toml = scurve(**tomllib.loads(text))
    dotted = scurve(**tomllib.loads('reference.frames_per_position = 3\ndark_frames = 2\n'
                                    'algorithms = ["cog", "gauss"]\n'))  # fmt: skip
    from_cli = scurve(
        **{"algorithms": "cog, gauss", "dark_frames": "2", "reference.frames_per_position": "3"}
    )
    assert from_toml.values() == dotted.values() == from_cli.values()
    assert from_toml.algorithms == ("cog", "gauss")
    assert from_toml.reference.frames_per_position == 3
    with pytest.raises(ConfigError, match="reference_frames: renamed to reference.frames_per_po"):
        scurve(**tomllib.loads("reference_frames = 3\n"))
    with pytest.raises(ConfigError, match="unknown centroid algorithm 'cgo'"):
        scurve(**tomllib.loads('algorithms = ["cog", "cgo"]\n'))
