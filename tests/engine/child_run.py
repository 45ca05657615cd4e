"""Run the fake scan in a child process (for kill / signal tests).

Usage: python -m engine.child_run RUN_DIR STATE_FILE [--resume] [--move-sleep S] [--n-points N]
Exit code: 0 success, 2 aborted, 1 failed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from procedures.engine import run_procedure
from procedures.progress import PlainProgress

from .fakes import FakeBench
from .procs import ScanProcedure


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("state_file", type=Path)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--move-sleep", type=float, default=0.1)
    parser.add_argument("--n-points", type=int, default=12)
    args = parser.parse_args()
    bench = FakeBench(move_sleep_s=args.move_sleep, state_file=args.state_file)
    outcome = run_procedure(
        ScanProcedure(n_points=args.n_points),
        bench,
        args.run_dir,
        resume=args.resume,
        progress=PlainProgress(sys.stdout),
    )
    return {"success": 0, "aborted": 2}.get(outcome.status, 1)


if __name__ == "__main__":
    sys.exit(main())
