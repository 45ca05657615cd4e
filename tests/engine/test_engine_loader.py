"""Operators' own procedure files."""

from __future__ import annotations

import textwrap

import pytest

from procedures.engine import run_procedure
from procedures.loader import ProcedureFileError, load_procedure_file
from station.runfile import Run

from .fakes import FakeBench
from .procs import ScanProcedure

ONE = """
from procedures.base import Param, Procedure
from procedures.steps import Acquire


class DarkSeries(Procedure):
    name = "dark-series"
    n = Param(3, minimum=1, unit="steps")

    def plan(self, bench):
        for k in range(self.n):
            yield Acquire(f"dark {k}", pose=None, frames=2, shutter_open=False)

    def analyze(self, run):
        return {"mean_adu": [float(r.mean_frame().mean()) for r in run.steps()]}
"""

SECOND = """

class Another(DarkSeries):
    name = "another"
"""


def write(tmp_path, text, name="my_proc.py"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_a_procedure_file_loads_and_runs(tmp_path):
    cls = load_procedure_file(write(tmp_path, ONE))
    assert cls.name == "dark-series"
    outcome = run_procedure(cls(n=2), FakeBench(), tmp_path / "run")
    assert outcome.status == "success"
    means = Run.open(tmp_path / "run").read_results()["dark-series"]["mean_adu"]
    assert len(means) == 2 and all(95 < m < 105 for m in means)


def test_zero_or_two_procedures_is_a_clear_error(tmp_path):
    empty = write(tmp_path, "from procedures.base import Procedure\nX = 1\n", "empty.py")
    with pytest.raises(ProcedureFileError, match="defines 0 procedures"):
        load_procedure_file(empty)
    two = write(tmp_path, ONE + SECOND, "two.py")
    with pytest.raises(ProcedureFileError, match=r"defines 2 procedures.*DarkSeries.*Another"):
        load_procedure_file(two)
    assert load_procedure_file(two, name="another").name == "another"
    assert load_procedure_file(two, name="DarkSeries").name == "dark-series"
    with pytest.raises(ProcedureFileError, match="named 'nope'"):
        load_procedure_file(two, name="nope")


def test_imported_procedures_do_not_count(tmp_path):
    text = f"from {ScanProcedure.__module__} import ScanProcedure\n" + ONE
    assert load_procedure_file(write(tmp_path, text)).name == "dark-series"


def test_bad_files(tmp_path):
    with pytest.raises(ProcedureFileError, match="does not exist"):
        load_procedure_file(tmp_path / "missing.py")
    with pytest.raises(ProcedureFileError, match="not a Python file"):
        load_procedure_file(write(tmp_path, ONE, "proc.txt"))
    with pytest.raises(ProcedureFileError, match="ZeroDivisionError"):
        load_procedure_file(write(tmp_path, "1 / 0\n", "boom.py"))
