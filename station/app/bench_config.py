"""A bench config file as the application reads it: validated, ``[acceptance]`` included.

The core (`station.config`) does not know which limit keys exist: the installed procedures
declare them (`acceptance_limits`). Here the application hands them in: the built-ins' and those
of any operator procedure file named on the command line. A stored run's config is read back
by the core as it was written (runs are data), without this check.
"""

from __future__ import annotations

from pathlib import Path

from station.config import BenchConfig, load_config


def operator_files(*names: str | Path) -> tuple[Path, ...]:
    """Those of `names` that are an operator's procedure file (``FILE.py``), not built-in names."""
    return tuple(Path(name) for name in names if str(name).endswith(".py"))


def load_bench_config(path: str | Path, *procedures: str | Path) -> BenchConfig:
    """Read and validate the config at `path`; its ``[acceptance]`` may name the limits of the
    built-in procedures and of the operator procedure files among `procedures`."""
    from procedures.loader import load_procedure_file  # the procedures load with the command
    from procedures.registry import acceptance_keys

    extra = tuple(load_procedure_file(file) for file in operator_files(*procedures))
    return load_config(path, acceptance_keys=acceptance_keys(*extra))
