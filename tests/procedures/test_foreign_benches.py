"""The S-curve's default algorithm on the out-of-family benches (configs/sim-foreign-*.toml,
issue 10 B), reduced grid scan (`bench.robustness.SMALL`, ``scan = grid``), noise off with the
noise stated, truth-scored: it must be no worse, on either axis, than plain resampling at the
commanded offsets (bench/robustness.py's reference line: the grid images at their commanded
offsets, no pupil-model registration).

Noise off and the randomness keyed by the seed make each figure deterministic.
On the benches whose effects all lie in the family that the model order can select (Noll terms,
charge diffusion, a sensitivity gradient) and on the in-family sim-cao2019, the default must
also reach 0.002 px per axis (issue 10 F).
Full-size figures: ``bench/robustness.py``.
"""

from __future__ import annotations

import pytest

from bench.robustness import BENCHES, REFERENCE_LINE, SMALL, bench_rms, run_bench

pytestmark = pytest.mark.slow

# benches whose every effect the model order can represent (Noll terms, diffusion, gradient)
IN_FAMILY = ("sim-cao2019", "diffusion", "trefoil", "gradient")
IN_FAMILY_RMS_MAX_PX = 0.002


@pytest.fixture(scope="module")
def bench_table(tmp_path_factory):
    """The truth-scored RMS table of one reduced noise-off run per bench, run once a module."""
    tables: dict[str, dict] = {}

    def table(bench: str) -> dict:
        if bench not in tables:
            out = tmp_path_factory.mktemp(bench)
            tables[bench] = bench_rms(run_bench(bench, False, out, SMALL))
        return tables[bench]

    return table


def test_the_suite_has_the_benches_of_issue_10():
    assert len(BENCHES) >= 6
    assert {"band", "diffusion", "gradient", "trefoil", "spiders", "combined", "camera"} <= set(
        BENCHES
    )


@pytest.mark.parametrize("bench", BENCHES)
def test_default_algorithm_no_worse_than_plain_resampling(bench, bench_table):
    table = bench_table(bench)
    (dx, dy), (rx, ry) = table["default"], table[REFERENCE_LINE]
    assert dx <= rx and dy <= ry, (
        f"{bench}: default {dx:.4f} / {dy:.4f} px, plain resampling at the commanded offsets "
        f"{rx:.4f} / {ry:.4f} px (truth-scored S-curve RMS x / y)"
    )


@pytest.mark.parametrize("bench", IN_FAMILY)
def test_default_algorithm_in_family_reaches_two_millipixels(bench, bench_table):
    table = bench_table(bench)
    dx, dy = table["default"]
    assert max(dx, dy) <= IN_FAMILY_RMS_MAX_PX, (
        f"{bench}: default {dx:.4f} / {dy:.4f} px > {IN_FAMILY_RMS_MAX_PX} px "
        "(truth-scored S-curve RMS x / y, noise off)"
    )
