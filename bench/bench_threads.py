"""Torch CPU threads (1 vs 2) and OpenMP's wait policy for eval, train and the throughput bench; prints wall times.

Each configuration runs in a fresh process (OMP_WAIT_POLICY is read when OpenMP starts):
* eval: `hett-uav eval --split val_seen --agent hett` (all 79 episodes), wall time and SR/NE (scores must not move);
* train: bench/bench_train_eval.py's training figure (AdamW steps/s on rollouts, the inner loop of
  `hett-uav train`) and its batched evaluation figure.

The ratio column is wall time over the best configuration's. --hog adds one busy process per CPU.

    python bench/bench_threads.py [--parts eval,train] [--hog] [--episodes N] [--repeat R] [--configs 0,2]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import cpu_hogs

REPO = Path(__file__).resolve().parent.parent
CONFIGS = [("threads 1", "1", None), ("threads 2", "2", None), ("threads 2, OMP passive", "2", "PASSIVE"),
           ("threads 1, OMP passive", "1", "PASSIVE"), ("threads 2, OMP active", "2", "ACTIVE")]


def run(cmd: list[str], wait_policy: str | None) -> tuple[float, subprocess.CompletedProcess]:
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if wait_policy is not None:
        env["OMP_WAIT_POLICY"] = wait_policy
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    return time.monotonic() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="eval,train")
    ap.add_argument("--hog", action="store_true")
    ap.add_argument("--episodes", type=int, default=0, help="eval: a seeded subset (0 = the whole split)")
    ap.add_argument("--repeat", type=int, default=1, help="eval: interleaved runs per configuration")
    ap.add_argument("--configs", default="", help="eval: comma-separated indices into CONFIGS (default all)")
    args = ap.parse_args()
    global CONFIGS
    if args.configs:
        CONFIGS = [CONFIGS[int(i)] for i in args.configs.split(",")]
    with cpu_hogs(args.hog) as hogs:
        print(f"bench_threads: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start"
              + (f", {len(hogs)} CPU hogs beside it" if hogs else ""))
        if "eval" in args.parts:
            rows = []
            with tempfile.TemporaryDirectory() as tmp:
                # interleaved, so a load that changes over the run hits every configuration alike
                for (label, threads, policy), _ in itertools.product(CONFIGS, range(1)) if args.repeat == 1 else \
                        [(c, r) for r in range(args.repeat) for c in CONFIGS]:
                    out_json = Path(tmp) / "eval.json"
                    cmd = [sys.executable, "-m", "hett_uav.cli", "eval", "--split", "val_seen", "--agent", "hett",
                           "--threads", threads, "--no-progress", "--json", str(out_json)]
                    if args.episodes:
                        cmd += ["--episodes", str(args.episodes)]
                    wall, out = run(cmd, policy)
                    score = ""
                    if out.returncode == 0 and out_json.exists():
                        s = json.loads(out_json.read_text())["summary"]["all"]
                        score = f"SR {s['sr_pct']:.1f} % NE {s['ne_m']:.2f} m ({s['n']} episodes)"
                    rows.append((label, wall, out.returncode, score))
            fastest = {}
            for label, wall, rc, _score in rows:
                if rc == 0:
                    fastest[label] = min(wall, fastest.get(label, wall))
            best = min(fastest.values())
            print(f"\neval val_seen (hett), fastest of {args.repeat} interleaved run(s) each")
            for label, wall in fastest.items():
                score = next(sc for lb, _, rc, sc in rows if lb == label and rc == 0)
                print(f"  {label:<24} wall {wall:7.1f} s  x{wall / best:4.2f} of best  {score}")
        if "train" in args.parts:
            print("\ntrain (bench_train_eval: AdamW steps on rollouts; batched eval)")
            for label, threads, policy in CONFIGS:
                cmd = [sys.executable, str(REPO / "bench/bench_train_eval.py"), "--threads", threads,
                       "--episodes", "16", "--steps", "5"]
                wall, out = run(cmd, policy)
                train = re.search(r"^training .*?: ([0-9.]+) steps/s", out.stdout, re.M)
                ev = re.search(r"^HETT evaluation, batch 16: ([0-9.]+) episodes/s", out.stdout, re.M)
                print(f"  {label:<24} wall {wall:7.1f} s  train {train.group(1) if train else '?'} steps/s  "
                      f"eval {ev.group(1) if ev else '?'} episodes/s  exit {out.returncode}")


if __name__ == "__main__":
    main()
