"""Wall time of `hett-uav [COMMAND] --help` (a fresh interpreter each run, as a user types it).

The target is under 0.5 s: parsing imports only the named subcommand's module, never torch. Prints the
median of N runs per command and, for the baseline, a bare `python -c pass` on the same machine.

    python bench/bench_cli_help.py [--runs 5]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

from hett_uav.cli import COMMANDS


def _median_s(argv: list[str], runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5, help="runs per command (default 5)")
    args = ap.parse_args()
    base = _median_s([sys.executable, "-c", "pass"], args.runs)
    print(f"python -c pass: {base:.3f} s (baseline)")
    for cmd in [None, *COMMANDS]:
        argv = [sys.executable, "-m", "hett_uav.cli"] + ([cmd] if cmd else []) + ["--help"]
        t = _median_s(argv, args.runs)
        name = f"hett-uav {cmd} --help" if cmd else "hett-uav --help"
        print(f"{name:34s} {t:.3f} s  ({t / base:.1f}x python -c pass){'' if t < 0.5 else '  OVER 0.5 s'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
