"""Lockstep: wall time of the demo flight and the HETT mission, and the same flight across speedups.

Parts (all by default):
* demo: `hett-uav fly --episode val_seen:2 --speedup max`, with and without lockstep: outcome, decisions,
  sim and wall time (the flight's own, from its summary, and the whole process's), NE.
* spread: the same episode with lockstep at speedups 5, 20, 50 and max (and, with --spread-free, without
  lockstep): end points, their largest pairwise distance (the flight-to-flight NE spread) and decisions.
* mission: missions/hett_demo_episode.yaml (the 21-step HETT mission) as `hett-uav mission run` flies it.
* suite: every mission in missions/, total wall time (the mission suite), flown as `mission run` does
  (one mission per CPU at a time; bench/bench_mission_speed.py compares it with earlier commits).

--hog runs one busy-looping process per CPU beside the bench (a loaded CI runner).

    python bench/bench_lockstep.py [--parts demo,spread,mission,suite] [--hog] [--spread-free]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import cpu_hogs

REPO = Path(__file__).resolve().parent.parent
EPISODE = "val_seen:2"


def fly(speedup: str, lockstep: bool, log_dir: Path) -> dict:
    cmd = [sys.executable, "-m", "hett_uav.cli", "fly", "--episode", EPISODE, "--speedup", speedup, "--json",
           "--no-png", "--log-dir", str(log_dir), "--lockstep" if lockstep else "--no-lockstep"]
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    wall = time.monotonic() - t0
    try:
        s = json.loads(out.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"outcome": f"no summary (exit {out.returncode})", "process_wall_s": wall}
    s["process_wall_s"] = wall
    return s


def row(label: str, s: dict) -> str:
    xy = s.get("final_xy_map")
    end = f"({xy[0]:.2f}, {xy[1]:.2f})" if xy else "-"
    return (f"{label:<26} {s.get('outcome', '?'):<18} {s.get('steps', '-'):>4} {s.get('sim_time_s', '-'):>7} "
            f"{s.get('wall_time_s', '-'):>7} {s['process_wall_s']:>8.2f} {s.get('ne_m', '-'):>6}  {end}")


HEADER = f"{'flight':<26} {'outcome':<18} {'dec':>4} {'sim_s':>7} {'wall_s':>7} {'proc_s':>8} {'NE_m':>6}  end xy_map"


def spread_m(runs: list[dict]) -> float:
    pts = [r["final_xy_map"] for r in runs if r.get("final_xy_map")]
    if len(pts) < 2:
        return math.nan
    return max(math.hypot(a[0] - b[0], a[1] - b[1]) for a, b in itertools.combinations(pts, 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="demo,spread,mission,suite")
    ap.add_argument("--hog", action="store_true", help="one busy process per CPU beside the bench")
    ap.add_argument("--spread-free", action="store_true", help="also the spread without lockstep")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    with cpu_hogs(args.hog) as hogs:
        print(f"bench_lockstep: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start"
              + (f", {len(hogs)} CPU hogs beside it" if hogs else ""))
        with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp:
            tmp = Path(tmp)
            if "demo" in parts:
                print(f"\ndemo flight ({EPISODE}) at speedup max\n{HEADER}")
                on = fly("max", True, tmp / "demo-on")
                print(row("max, lockstep", on))
                off = fly("max", False, tmp / "demo-off")
                print(row("max, no lockstep", off))
            if "spread" in parts:
                for lockstep in (True, False) if args.spread_free else (True,):
                    tag = "lockstep" if lockstep else "no lockstep"
                    print(f"\nspread across speedups ({EPISODE}, {tag})\n{HEADER}")
                    runs = []
                    for sp in ("5", "20", "50", "max"):
                        r = fly(sp, lockstep, tmp / f"spread-{tag}-{sp}")
                        runs.append(r)
                        print(row(f"speedup {sp}, {tag}", r))
                    steps = sorted({r.get("steps") for r in runs}, key=str)
                    print(f"flight-to-flight NE spread ({tag}): {spread_m(runs):.3f} m; decisions: {steps}")
            if "mission" in parts or "suite" in parts:
                from hett_uav.onboard.missions import collect_missions, run_mission

                missions = collect_missions(REPO / "missions")
                if "mission" in parts:
                    m = next(x for x in missions if x.path.name == "hett_demo_episode.yaml")
                    r = run_mission(m, None, tmp / "mission")
                    print(f"\nHETT mission {m.path.name} (speedup {m.speedup:g}): {r.outcome}, {r.steps} decisions, "
                          f"{'PASS' if r.passed else 'FAIL'}, sim {r.sim_time_s} s, wall {r.wall_time_s:.2f} s "
                          "(runner to exit, agent and vehicle processes included)")
                if "suite" in parts:
                    from hett_uav.onboard.cli_mission import default_jobs, fly_all

                    jobs = min(default_jobs(), len(missions))
                    t0 = time.monotonic()
                    results = fly_all(missions, None, tmp / "suite", jobs)  # as `hett-uav mission run missions/`
                    wall = time.monotonic() - t0
                    print(f"\nmission suite missions/ ({len(results)} missions, {jobs} at a time): "
                          f"{sum(r.passed for r in results)}/{len(results)} passed, wall {wall:.1f} s")
                    for r in results:
                        print(f"  {r.name:<28} {r.outcome:<18} wall {r.wall_time_s:6.2f} s")


if __name__ == "__main__":
    main()
