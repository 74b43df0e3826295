"""Wall time of the 21-step HETT mission and of the mission suite, against baseline commits in the same run.

Each run is the whole command a user types, timed from outside: `hett-uav mission run FILE_OR_DIR` as
a child process (the runner, the agent `hett-uav fly` and the vehicle `hett-uav sim`). A baseline is
another commit of this repository, unpacked with `git archive` into a temporary folder and run from
there (its own code and its own missions/ files); runs alternate between this tree and the baselines,
so a change in the machine's load hits both alike.

* mission: missions/hett_demo_episode.yaml (val_seen:2 flown by HETT, 21 decisions), median of
  --repeat runs, split into start-up (command start to the agent's first exchange with its vehicle,
  from decisions.jsonl), flight (the agent's own flight wall time, summary.json) and the rest (logs,
  the flight picture, process exits, the runner's checks). Also the end point and decisions of each
  run: under lockstep they must not change.
* suite: every mission in missions/, this tree with its default --jobs and with --jobs 1, and each
  baseline as its own code runs it (one after another).

    python bench/bench_mission_speed.py [--parts mission,suite] [--repeat 5] [--suite-repeat 2]
        [--baselines ae4acee,e650c28]

ae4acee is main before the start-up and --jobs work; e650c28 is the code before lockstep (its missions
fly at speedup 10 on a free-running vehicle). Timings depend on the machine's load: the bench prints the
load average at the start and the end; compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
MISSION = "missions/hett_demo_episode.yaml"


def unpack(rev: str, into: Path) -> Path:
    """Commit `rev` of this repository as plain files under `into/rev`."""
    out = into / rev
    out.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out


def mission_run(tree: Path, target: str, work: Path, extra: list[str] = ()) -> dict:
    """`hett-uav mission run` of `tree`'s code on `tree`'s `target`; wall time and the runner's JSON."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, "-m", "hett_uav.cli", "mission", "run", str(tree / target), "--work-dir", str(work),
           "--json", *extra]
    t0_unix, t0 = time.time(), time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree, timeout=1800)
    wall = time.monotonic() - t0
    try:
        results = json.loads(out.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        results = []
    return {"wall_s": wall, "t0_unix": t0_unix, "results": results, "code": out.returncode,
            "stderr": out.stderr[-400:]}


def breakdown(run: dict) -> dict:
    """Start-up, flight and the rest of a one-mission run, from the agent's logs."""
    r = run["results"][0] if run["results"] else {}
    logs = Path(r.get("log_dir", "")) / "logs"
    row = {"wall_s": run["wall_s"], "passed": r.get("passed"), "steps": r.get("steps"), "ne_m": r.get("ne_m")}
    try:
        summary = json.loads((logs / "summary.json").read_text())
        events = [json.loads(line) for line in (logs / "decisions.jsonl").read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        return row
    after_plan = [e for e in events if e.get("text") != "plan" and "wall_time_s" in e]
    if after_plan:
        row["startup_s"] = after_plan[0]["wall_time_s"] - run["t0_unix"]
    row["flight_s"] = float(summary.get("wall_time_s") or 0.0)
    if "startup_s" in row:
        row["rest_s"] = run["wall_s"] - row["startup_s"] - row["flight_s"]
    row["end"] = summary.get("final_xy_map")
    return row


def med(rows: list[dict], key: str) -> str:
    vals = [r[key] for r in rows if r.get(key) is not None]
    if not vals:
        return "-"
    return f"{statistics.median(vals):.2f} ({min(vals):.2f}-{max(vals):.2f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="mission,suite")
    ap.add_argument("--repeat", type=int, default=5, help="runs of the HETT mission per tree")
    ap.add_argument("--suite-repeat", type=int, default=2, help="runs of the suite per tree and setting")
    ap.add_argument("--baselines", default="ae4acee,e650c28", help="commits to compare with (comma-separated)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    print(f"bench_mission_speed: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the start")
    with tempfile.TemporaryDirectory(prefix="bench-mission-speed-") as tmp:
        tmp = Path(tmp)
        trees = {"this tree": REPO}
        for rev in [r for r in args.baselines.split(",") if r]:
            trees[rev] = unpack(rev, tmp / "trees")
            # its own built-in city (an older generator caches another one): made now, not in a timed run
            subprocess.run([sys.executable, "-c", "from hett_uav.citynav.cache import ensure_data; ensure_data()"],
                           env=dict(os.environ, PYTHONPATH=str(trees[rev])), cwd=trees[rev], check=True)
        if "mission" in parts:
            rows: dict[str, list[dict]] = {k: [] for k in trees}
            for i in range(args.repeat):
                for k, (label, tree) in enumerate(trees.items()):
                    rows[label].append(breakdown(mission_run(tree, MISSION, tmp / f"m-{k}-{i}")))
            print(f"\n21-step HETT mission ({MISSION}), whole `hett-uav mission run FILE`, median (min-max) of "
                  f"{args.repeat}; seconds")
            print(f"{'code':<10} {'total':>18} {'start-up':>18} {'flight':>18} {'rest':>18}  "
                  "pass  decisions  end xy_map")
            for label, rs in rows.items():
                ends = sorted({tuple(round(v, 2) for v in r["end"][:2]) for r in rs if r.get("end")})
                steps = sorted({r.get("steps") for r in rs}, key=str)
                print(f"{label:<10} {med(rs, 'wall_s'):>18} {med(rs, 'startup_s'):>18} {med(rs, 'flight_s'):>18} "
                      f"{med(rs, 'rest_s'):>18}  {sum(bool(r.get('passed')) for r in rs)}/{len(rs)}  "
                      f"{steps}  {ends}")
            new = statistics.median(r["wall_s"] for r in rows["this tree"])
            for label in list(trees)[1:]:
                print(f"ratio {label} / this tree: {statistics.median(r['wall_s'] for r in rows[label]) / new:.2f}x")
        if "suite" in parts:
            settings = [("this tree", REPO, []), ("this tree, --jobs 1", REPO, ["--jobs", "1"])]
            settings += [(label, tree, []) for label, tree in trees.items() if tree != REPO]
            walls: dict[str, list[float]] = {s[0]: [] for s in settings}
            passed: dict[str, list[str]] = {s[0]: [] for s in settings}
            for i in range(args.suite_repeat):
                for k, (label, tree, extra) in enumerate(settings):
                    run = mission_run(tree, "missions", tmp / f"s-{k}-{i}", extra)
                    walls[label].append(run["wall_s"])
                    rs = run["results"]
                    passed[label].append(f"{sum(bool(r.get('passed')) for r in rs)}/{len(rs)}")
            from hett_uav.onboard.cli_mission import default_jobs

            print(f"\nmission suite (missions/ of each tree), whole `hett-uav mission run missions/`, median (min-max) "
                  f"of {args.suite_repeat}; this tree's default --jobs here: {default_jobs()}")
            for label, ws in walls.items():
                print(f"{label:<22} {statistics.median(ws):7.1f} s ({min(ws):.1f}-{max(ws):.1f})  passed "
                      f"{', '.join(passed[label])}")
            new = statistics.median(walls["this tree"])
            for label in list(walls)[1:]:
                print(f"ratio {label} / this tree: {statistics.median(walls[label]) / new:.2f}x")
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
