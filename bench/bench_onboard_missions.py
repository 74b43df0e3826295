"""Closed-loop missions: wall time, sim time, achieved speedup over real time, missions per minute.

Each mission runs as in `hett-uav mission run`: the runner, the agent (`hett-uav fly`) and the vehicle
(sim_bridge) in three processes on loopback. By default it flies the tiny test city's reach mission
(scripted policy, so the figures measure the loop, not the network) at several speedups.

    python bench/bench_onboard_missions.py [--mission FILE] [--data ROOT] [--speedups 5,10,20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", default=str(REPO / "tests/onboard/missions/reach_merton_hall.yaml"))
    ap.add_argument("--data", default=None, help="data root (default: the tiny test city, built in a temp dir)")
    ap.add_argument("--speedups", default="5,10,20")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from hett_uav.onboard.missions import load_mission, run_mission

    with tempfile.TemporaryDirectory(prefix="bench-missions-") as tmp:
        root = args.data
        if root is None:
            sys.path.insert(0, str(REPO / "tests/onboard"))
            from tinycity import make_tiny_city

            root = make_tiny_city(Path(tmp) / "city")
        base = load_mission(args.mission)
        print(f"mission {base.name} ({base.policy} policy) on {root}")
        print(f"{'speedup':>8} {'runs':>5} {'pass':>5} {'wall s':>8} {'sim s':>8} {'x real':>7} {'missions/min':>13}")
        for k in [float(s) for s in args.speedups.split(",")]:
            m = dataclasses.replace(base, speedup=k)
            walls, sims, passed = [], [], 0
            t0 = time.monotonic()
            for i in range(args.repeat):
                r = run_mission(m, root, Path(tmp) / f"k{k:g}-{i}")
                passed += r.passed
                walls.append(r.wall_time_s)
                if r.sim_time_s:
                    sims.append(r.sim_time_s)
            total = time.monotonic() - t0
            wall, sim = statistics.median(walls), statistics.median(sims) if sims else float("nan")
            print(f"{k:8g} {args.repeat:5d} {passed:5d} {wall:8.2f} {sim:8.2f} {sim / wall:7.2f} "
                  f"{60.0 * args.repeat / total:13.1f}")
        print("wall s = whole mission incl. process start-up; x real = flight sim time / mission wall time")


if __name__ == "__main__":
    main()
