"""Suite-wide checks.

With STATION_EXPECT_NO_SIMD=1 (`make test-nosimd`, the second pass of .ci/run) the session
refuses to start unless every one of numpy's SIMD dispatch targets is switched off: that pass
stands for another CPU, so it must not silently run on this one's kernels (docs/architecture.md,
"The same numbers on any CPU").

The `sim_run` fixture: finished simulated runs of the shipped configs on the named reduced
presets (`station/app/presets.py`), one per set of arguments, shared by the whole session; a
test that needs its own bench gives its edits of the shipped config (`config_edits`).
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


def _dispatch_state() -> dict[str, bool]:
    """numpy's SIMD dispatch targets -> whether this process uses them."""
    from numpy._core import _multiarray_umath as umath

    return {name: bool(umath.__cpu_features__.get(name)) for name in umath.__cpu_dispatch__}


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get("STATION_EXPECT_NO_SIMD") != "1":
        return
    still_on = [name for name, on in _dispatch_state().items() if on]
    if still_on:
        raise pytest.UsageError(
            f"STATION_EXPECT_NO_SIMD=1 but numpy still dispatches to {' '.join(still_on)}: set "
            "NPY_DISABLE_CPU_FEATURES to numpy's whole dispatch list (run `make test-nosimd`)"
        )


def pytest_report_header(config: pytest.Config) -> str | None:
    if os.environ.get("STATION_EXPECT_NO_SIMD") != "1":
        return None
    from numpy._core import _multiarray_umath as umath

    off = " ".join(_dispatch_state()) or "none"
    return f"numpy SIMD dispatch off: {off} (baseline {' '.join(umath.__cpu_baseline__)})"


def _edited(data: dict[str, Any], edits: dict[str, Any]) -> dict[str, Any]:
    """TOML data `data` with the nested table `edits` merged over it (a None value removes the
    key); `KeyError` for an edit of a table the config does not have."""
    for key, value in edits.items():
        if value is None:
            del data[key]
        elif isinstance(value, dict):
            _edited(data[key], value)
        else:
            data[key] = value
    return data


@pytest.fixture(scope="session")
def sim_run(tmp_path_factory) -> Callable[..., Path]:
    """`sim_run(config, procedure, preset=None, *, config_edits=None, **overrides)`: the run
    directory of a finished simulated run of a shipped config (`sim-cao2019`, ...), its
    parameters the named reduced preset of `station/app/presets.py` with `overrides` on top (a
    `Path` value, such as a reference run, is passed as its string). `config_edits`, a nested
    table such as ``{"sim": {"detector": {"noise": False}}}``, is merged over the config's TOML
    data first (a None value removes the key). Written by `station.app.runner.run_single` as
    `station run` does, quietly and without a report; the same arguments give the same run,
    shared by every test of the session (read only: a test that changes a run copies it)."""
    from station.app.presets import preset as named_preset
    from station.app.runner import run_single
    from station.config import load_config_dict
    from station.configs import shipped_config

    runs: dict[str, Path] = {}

    def run(
        config: str,
        procedure: str,
        preset: str | None = None,
        *,
        config_edits: dict[str, Any] | None = None,
        **overrides: Any,
    ) -> Path:
        overrides = {k: str(v) if isinstance(v, Path) else v for k, v in overrides.items()}
        values = named_preset(procedure, preset, **overrides) if preset else overrides
        key = json.dumps([config, procedure, values, config_edits], sort_keys=True)
        if key not in runs:
            out = tmp_path_factory.mktemp(f"sim-run-{procedure}")
            path = shipped_config(config)
            data = tomllib.loads(path.read_text(encoding="utf-8"))
            # as `load_config(path)` reads it, with the edits merged over the TOML data
            bench = load_config_dict(_edited(data, config_edits or {}), str(path), path.parent)
            runs[key] = run_single(
                procedure, bench, out, values, name=procedure, progress_mode="quiet", report=False
            )
        return runs[key]

    return run
