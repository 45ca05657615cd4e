"""Suite-wide checks.

With STATION_EXPECT_NO_SIMD=1 (`make test-nosimd`, the second pass of .ci/run) the session
refuses to start unless every one of numpy's SIMD dispatch targets is switched off: that pass
stands for another CPU, so it must not silently run on this one's kernels (docs/architecture.md,
"The same numbers on any CPU").
"""

from __future__ import annotations

import os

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
