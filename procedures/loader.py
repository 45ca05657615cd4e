"""Load an operator's own procedure from a Python file named on the command line.

A file runs only when an operator names it explicitly (``station run --procedure-file F``):
never from a config or a run file (runs are data, never code). The file must define exactly one
`Procedure` subclass, or the one asked for by `name` (its ``name`` attribute or class name).
Classes merely imported into the file (e.g. a built-in procedure) do not count.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import sys
from pathlib import Path

from station.errors import StationError

from .base import Procedure


class ProcedureFileError(StationError):
    """An operator's procedure file cannot be loaded or does not define one procedure."""


def load_procedure_file(path: str | Path, name: str | None = None) -> type[Procedure]:
    """Import `path` and return its `Procedure` subclass (the one named `name`, if given)."""
    path = Path(path).expanduser().resolve()
    if not path.is_file():
        raise ProcedureFileError(f"procedure file {path} does not exist; check the path")
    if path.suffix != ".py":
        raise ProcedureFileError(f"procedure file {path} is not a Python file (.py)")
    digest = hashlib.sha256(str(path).encode()).hexdigest()[:12]
    module_name = f"station_user_procedure_{digest}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ProcedureFileError(f"cannot import {path} as a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses and pickling-free introspection need it
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        sys.modules.pop(module_name, None)
        raise ProcedureFileError(
            f"importing procedure file {path} failed: {type(exc).__name__}: {exc}; fix the file"
        ) from exc
    found = [
        obj
        for obj in vars(module).values()
        if inspect.isclass(obj)
        and issubclass(obj, Procedure)
        and obj.__module__ == module_name
        and not inspect.isabstract(obj)
    ]
    if name is not None:
        found = [cls for cls in found if name in (cls.name, cls.__name__)]
        if len(found) != 1:
            raise ProcedureFileError(
                f"{path} defines {len(found)} procedure(s) named {name!r}; expected exactly one"
            )
        return found[0]
    if len(found) != 1:
        names = ", ".join(f"{cls.__name__} ({cls.name!r})" for cls in found) or "none"
        raise ProcedureFileError(
            f"{path} defines {len(found)} procedures ({names}); define exactly one Procedure "
            "subclass, or name the one to run"
        )
    return found[0]
