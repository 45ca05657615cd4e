"""The S-curve's default algorithm on the out-of-family benches (configs/sim-foreign-*.toml,
issue 10 B), reduced scan, noise off with the noise stated, truth-scored: it must be no worse, on
either axis, than plain resampling at the commanded offsets (bench/robustness.py's reference
line: the grid images at their commanded offsets, no pupil-model registration).

Noise off and the randomness keyed by the seed make each figure deterministic. Benches where
the default is worse today are strict xfails carrying the measured numbers: they document the
gap that issue 10 parts C/D close, and turn into failures (to be unmarked) once it is closed.
Full-size figures: ``bench/robustness.py``.
"""

from __future__ import annotations

import pytest

from bench.robustness import BENCHES, REFERENCE_LINE, SMALL, bench_rms, run_bench

pytestmark = pytest.mark.slow

# measured on this reduced scan: default (epsf_model) vs the reference line, truth-scored x / y px
# (after the grid fluxes came from the lamp read-back and `auto` became the registration default)
GAPS: dict[str, str] = {
    "diffusion": "epsf_model 0.0055 / 0.0054 px vs plain resampling 0.0041 / 0.0047 px",
    "trefoil": "epsf_model 0.0046 / 0.0127 px vs plain resampling 0.0068 / 0.0061 px (y)",
    "combined": "epsf_model 0.0059 / 0.0094 px vs plain resampling 0.0041 / 0.0046 px",
    "everything": "epsf_model 0.0076 / 0.0097 px vs plain resampling 0.0040 / 0.0047 px",
}


def _case(bench: str):
    if bench in GAPS:
        return pytest.param(bench, marks=pytest.mark.xfail(strict=True, reason=GAPS[bench]))
    return bench


def test_the_suite_has_the_benches_of_issue_10():
    assert len(BENCHES) >= 6
    assert {"band", "diffusion", "gradient", "trefoil", "spiders", "combined", "camera"} <= set(
        BENCHES
    )


@pytest.mark.parametrize("bench", [_case(b) for b in BENCHES])
def test_default_algorithm_no_worse_than_plain_resampling(bench, tmp_path):
    table = bench_rms(run_bench(bench, False, tmp_path, SMALL))
    (dx, dy), (rx, ry) = table["default"], table[REFERENCE_LINE]
    assert dx <= rx and dy <= ry, (
        f"{bench}: default {dx:.4f} / {dy:.4f} px, plain resampling at the commanded offsets "
        f"{rx:.4f} / {ry:.4f} px (truth-scored S-curve RMS x / y)"
    )
