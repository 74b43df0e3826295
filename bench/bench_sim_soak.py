"""Soak: an hour (default) of sim time at 50 Hz position telemetry, memory at start and end.

Runs sim_bridge.soak.run_soak in-process and unpaced: a signed onboard link streaming the onboard
profile (GLOBAL_POSITION_INT at 50 Hz), Offboard setpoints at 20 Hz through the parser and signature
check, a mission every minute, a garbage datagram every second. Prints the Python heap (tracemalloc),
RSS and allocated blocks at each sample, and the growth after the first two sim minutes (warm-up).

    /work/venv/bin/python bench/bench_sim_soak.py [--sim-s 3600] [--sample-every 300] [--no-trace]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from sim_bridge.soak import run_soak  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=3600.0, help="sim seconds to fly (default one hour)")
    ap.add_argument("--sample-every", type=float, default=300.0, help="memory sample period, sim seconds")
    ap.add_argument("--no-trace", action="store_true", help="skip tracemalloc (about 6x faster; no heap bytes)")
    args = ap.parse_args()
    r = run_soak(args.sim_s, args.sample_every, trace=not args.no_trace)
    print(f"soak: {r.sim_s:g} s sim in {r.wall_s:.1f} s wall ({r.sim_s / r.wall_s:.0f}x), "
          f"GLOBAL_POSITION_INT {r.position_msgs_per_sim_s:.2f} per sim s, {r.telemetry_sent} messages sent, "
          f"modes {sorted(r.modes_flown)}, {r.mission_items_reached} mission items reached, "
          f"armed at end: {r.armed_at_end}")
    print("received: " + ", ".join(f"{k} {c}" for k, c in r.rx.items() if c))
    print(f"{'sim_s':>8}{'heap_KiB':>11}{'rss_MiB':>10}{'blocks':>10}")
    for sim_s, heap, rss, blocks in r.samples:
        print(f"{sim_s:>8.0f}{heap / 1024:>11.1f}{rss / 2**20:>10.2f}{blocks:>10}")
    first, last = r.samples[0], r.samples[-1]
    print(f"memory at start: heap {first[1] / 1024:.1f} KiB, RSS {first[2] / 2**20:.2f} MiB; "
          f"at end: heap {last[1] / 1024:.1f} KiB, RSS {last[2] / 2**20:.2f} MiB")
    warm = min(120.0, r.sim_s / 2)
    heap_g, rss_g, blocks_g = r.growth(warm)
    print(f"growth after {warm:g} s warm-up: heap {heap_g / 1024:+.1f} KiB, RSS {rss_g / 2**20:+.2f} MiB, "
          f"blocks {blocks_g:+d}")


if __name__ == "__main__":
    main()
