"""HETT on real PX4 SITL (SIH) against HETT on sim_bridge: the same episodes, the same agent, NE compared.

For each episode the shipped HETT flies `hett-uav fly --episode E --connect ... --camera ...` twice:
against `hett-uav sim` started at the episode's start, and against PX4 SIH booted there (`--home` from
`hett-uav camera --print-home --episode E`) with frames from `hett-uav camera --follow` on PX4's camera
link. Both vehicles start heading north (PX4 SIH boots so), both at the same speed factor. Prints one row
per episode and the median |NE(PX4) - NE(sim_bridge)|.

    python bench/bench_px4_vs_sim.py [--episodes test_unseen:0,test_unseen:1,...] [--speed 5]

Needs PX4 SIH at ../shared/autopilots/px4-sih/run beside the repository (or $HETT_UAV_PX4_SIH).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests" / "px4"))
sys.path.insert(0, str(REPO))

DEFAULT_EPISODES = ",".join(f"test_unseen:{i}" for i in range(5))


def fly(args: list[str], timeout_s: float = 900.0) -> dict:
    """`hett-uav fly ARGS --json`: its summary (the last stdout line)."""
    done = subprocess.run([sys.executable, "-m", "hett_uav.cli", "fly", *args, "--json", "--no-png"],
                          capture_output=True, text=True, timeout=timeout_s, check=False,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines = done.stdout.strip().splitlines()
    try:
        return json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        return {"outcome": f"no summary (exit {done.returncode}): {done.stderr.strip()[-200:]}"}


def _outcome(summary: dict) -> str:
    """The outcome, with its detail where the flight did not end by the policy (e.g. who took over)."""
    if summary["outcome"] in ("arrived", "step_limit") or not summary.get("detail"):
        return summary["outcome"]
    return f"{summary['outcome']} ({summary['detail']})"


def on_sim(root: Path, episode: str, map_name: str, start_xy, speed: float, work: Path) -> dict:
    from hett_uav.onboard.simproc import SimLaunch, SimProcess, free_udp_port

    port = free_udp_port()
    start = (start_xy[0], start_xy[1], math.pi / 2)  # heading north, as PX4 SIH boots
    launch = SimLaunch(data_root=root, map_name=map_name, start=start, speedup=speed, api_port=port, lockstep=False)
    with SimProcess(launch, log_path=work / "sim.log") as sim:
        return fly(["--data", str(root), "--episode", episode, "--connect", f"udpin:127.0.0.1:{port}",
                    "--speedup", f"{speed:g}", "--camera", f"tcp://{sim.camera[0]}:{sim.camera[1]}",
                    "--log-dir", str(work / "sim-logs")])


def on_px4(root: Path, episode: str, map_name: str, speed: float, work: Path) -> dict:
    from px4sih import Rig, print_home

    home = print_home("--data", str(root), "--episode", episode)
    with Rig(work / "px4", root, map_name, home, speed) as rig:
        return fly([*rig.fly_args(root, map_name), "--episode", episode, "--log-dir", str(work / "px4-logs")])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", default=DEFAULT_EPISODES, help="comma-separated SPLIT:N")
    ap.add_argument("--speed", type=float, default=5.0, help="speed factor of both vehicles")
    ap.add_argument("--data", default=None, help="data root (default: the built-in synthetic city)")
    args = ap.parse_args()

    from px4sih import run_script

    from hett_uav.citynav.cache import ensure_data
    from hett_uav.citynav.dataset import CityNavDataset

    if not run_script().exists():
        print(f"PX4 SIH not found at {run_script()}", file=sys.stderr)
        return 2
    root = ensure_data(args.data)
    ds = CityNavDataset(root)
    print(f"# HETT on PX4 SIH vs sim_bridge, speed {args.speed:g}, data {root}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print("| episode | map | sim_bridge: outcome, NE m | PX4 SIH: outcome, NE m | abs NE diff m | "
          "final positions apart m |")
    print("|---|---|---|---|---|---|")
    diffs, aparts = [], []
    t0 = time.monotonic()
    for episode in args.episodes.split(","):
        split, _, n = episode.partition(":")
        ep = ds.episodes(split)[int(n)]
        with tempfile.TemporaryDirectory(prefix="bench-px4-") as tmp:
            work = Path(tmp)
            s = on_sim(root, episode, ep.map_name, ep.start_pose()[:2], args.speed, work)
            p = on_px4(root, episode, ep.map_name, args.speed, work)
        diff = apart = math.nan
        if "ne_m" in s and "ne_m" in p:
            diff = abs(p["ne_m"] - s["ne_m"])
            apart = math.dist(p["final_xy_map"][:2], s["final_xy_map"][:2])
            diffs.append(diff)
            aparts.append(apart)
        print(f"| {episode} | {ep.map_name} | {_outcome(s)}, {s.get('ne_m', 'n/a')} | "
              f"{_outcome(p)}, {p.get('ne_m', 'n/a')} | {diff:.1f} | {apart:.1f} |", flush=True)
    if diffs:
        print(f"median abs NE difference: {statistics.median(diffs):.1f} m over {len(diffs)} episodes; "
              f"median distance between final positions: {statistics.median(aparts):.1f} m; "
              f"wall {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
