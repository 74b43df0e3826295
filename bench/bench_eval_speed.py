#!/usr/bin/env python3
"""Evaluation speed of the shipped HETT: where the time goes, and the faster path against the current one.

    python bench/bench_eval_speed.py [--episodes 64] [--threads 1] [--repeats 2] [--split val_unseen]

Rows (the same episodes, renderers built beforehand): `current` is what `hett-uav eval` runs (batch 16);
`batch 64` steps 64 episodes per network call; `fused` folds the Darknet's batch norms into its
convolutions (`policy.inference`). Each row prints episodes/s, the ratio against `current`, SR, and how
many episodes flew exactly the same trajectory and had the same success as under `current` (float
rounding moves the continuous goal a little, so trajectories differ in the last digits), and the largest
change of an episode's NE. Then the share of `current`'s time
in the Darknet, the rest of the network, rendering, and the rest (timers around each), and the renderer's
pyramid build (once per map) before and after the strided max-pool. Issue 10 asks for 20 episodes/s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="CityNav data root (default: the built-in synthetic city)")
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--episodes", type=int, default=64, help="episodes (batch 64 needs 64 to differ from 16)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2, help="runs of each path (the best is kept)")
    args = ap.parse_args()

    import numpy as np
    import torch

    from hett_uav.citynav import render
    from hett_uav.citynav.cache import ensure_data
    from hett_uav.citynav.tasks import Benchmark, select
    from hett_uav.policy.checkpoint import load_checkpoint
    from hett_uav.policy.cli_eval import DEFAULT_CHECKPOINT
    from hett_uav.policy.evaluate import HettAgent, run_episodes
    from hett_uav.policy.policy import PolicyBatch

    torch.set_num_threads(args.threads)
    bench = Benchmark(ensure_data(args.data))
    tasks = select(bench.tasks(args.split), args.episodes, seed=0)
    ck = load_checkpoint(DEFAULT_CHECKPOINT)
    maps = sorted({t.map_name for t in tasks})

    raster = bench.raster(maps[0])
    height = np.where(np.isnan(raster.height_m), -1e9, raster.height_m).astype(np.float32)
    t0 = time.perf_counter()
    h, w = height.shape[0] // 2 * 2, height.shape[1] // 2 * 2
    height[:h, :w].reshape(h // 2, 2, w // 2, 2).max(axis=(1, 3))
    t_old = time.perf_counter() - t0
    t0 = time.perf_counter()
    render._max_pool2(height)
    t_new = time.perf_counter() - t0
    t0 = time.perf_counter()
    for m in maps:
        bench.renderer(m)
    t_build = time.perf_counter() - t0
    print(f"{len(tasks)} {args.split} episodes on {len(maps)} maps, torch threads {torch.get_num_threads()}; "
          f"renderers built in {t_build:.1f} s; first pyramid max-pool of {maps[0]} {t_old:.2f} s (reshape) -> "
          f"{t_new:.2f} s (strided)")

    def run(batch: int, fuse: bool):
        agent = HettAgent(PolicyBatch(ck.model, ck.policy_config, fuse_darknet=fuse))
        t = time.perf_counter()
        res = run_episodes(agent, bench, tasks, batch)
        return time.perf_counter() - t, res

    paths = (("current", 16, False), ("batch 64", 64, False), ("fused", 16, True), ("fused, batch 64", 64, True))
    best: dict[str, float] = {}
    results: dict[str, list] = {}
    for _ in range(args.repeats):  # round robin, so that a change of the machine's load hits every path
        for name, batch, fuse in paths:
            s, res = run(batch, fuse)
            best[name] = min(best.get(name, float("inf")), s)
            results[name] = res
    base_s, base = best["current"], results["current"]
    print(f"best of {args.repeats} runs each, interleaved")
    print(f"{'path':<18}{'episodes/s':>12}{'ratio':>8}   SR %   same trajectory / success, max |NE change| m")
    for name, _, _ in paths:
        s, res = best[name], results[name]
        same = sum(a["trajectory"] == b["trajectory"] for a, b in zip(base, res, strict=True))
        succ = sum(a["success"] == b["success"] for a, b in zip(base, res, strict=True))
        dne = max(abs(a["ne_m"] - b["ne_m"]) for a, b in zip(base, res, strict=True))
        print(f"{name:<18}{len(tasks) / s:>12.2f}{base_s / s:>8.2f}{_sr(res):>7.1f}   {same} / {succ} of "
              f"{len(tasks)}, {dne:.2f}")

    timers = {"darknet": 0.0, "network (rest)": 0.0, "render": 0.0}
    policy = PolicyBatch(ck.model, ck.policy_config)
    model = policy.model
    enc, step, rend = model.encode_views, PolicyBatch._network_step, render.Renderer.render

    def timed_enc(view):
        t = time.perf_counter()
        out = enc(view)
        timers["darknet"] += time.perf_counter() - t
        return out

    def timed_step(self, *a):
        t = time.perf_counter()
        out = step(self, *a)
        timers["network (rest)"] += time.perf_counter() - t
        return out

    def timed_render(self, *a):
        t = time.perf_counter()
        out = rend(self, *a)
        timers["render"] += time.perf_counter() - t
        return out

    model.encode_views = timed_enc
    PolicyBatch._network_step = timed_step
    render.Renderer.render = timed_render
    try:
        t = time.perf_counter()
        run_episodes(HettAgent(policy), bench, tasks, 16)
        total = time.perf_counter() - t
    finally:
        del model.encode_views
        PolicyBatch._network_step = step
        render.Renderer.render = rend
    timers["network (rest)"] -= timers["darknet"]
    rest = total - sum(timers.values())
    print(f"current path, {total:.1f} s: " + ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in timers.items())
          + f", the rest (control, metrics, Python) {100 * rest / total:.0f} %")
    flops = model.estimate_flops()["darknet"]
    print(f"the Darknet: {flops / 1e9:.2f} GFLOP a decision; 20 episodes/s at 18 decisions an episode needs "
          f"{20 * 18 * flops / 1e9:.0f} GFLOP/s for it alone")
    return 0


def _sr(results) -> float:
    return 100.0 * sum(r["success"] for r in results) / len(results)


if __name__ == "__main__":
    sys.exit(main())
