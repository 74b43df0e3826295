#!/usr/bin/env python3
"""Evaluation speed of a HETT checkpoint: where the time goes, the faster paths, and a baseline checkpoint.

    python bench/bench_eval_speed.py [--episodes 64] [--threads 1] [--repeats 2] [--split val_unseen]
    python bench/bench_eval_speed.py --baseline f5d5762    # the shipped default against f5d5762's
    python bench/bench_eval_speed.py --checkpoint CK.safetensors --baseline OTHER.safetensors

`--checkpoint` (default: the shipped one) is the checkpoint under test. Rows (the same episodes, renderers
built beforehand): `current` is what `hett-uav eval` runs (batch 16); `N workers` is `hett-uav eval
--workers N`: current's batches flown by N forked processes of one torch thread each (--workers, default 2:
the two cores issue 10 asks 20 episodes/s of; the same results as `current` at --threads 1); `plain` and
`plain, N workers` run them without the evaluation's exact shortcuts (`viewpath.exact_shortcuts`: the view
path's pixel stages two views at a time, the last transformer block over the query rows only, and the exact
2 x 2 area pool; the same bits, so "same trajectory" must be every episode); `batch 64`
steps 64 episodes per network call; `fused` folds the Darknet's batch norms into its convolutions
(`policy.inference`), only for a model with a Darknet ("n/a" for a view path encoder). Each row prints
episodes/s, the ratio against `current`, SR, and how many episodes flew exactly the same trajectory and
had the same success as under `current` (float rounding moves the continuous goal a little, so trajectories
differ in the last digits), and the largest change of an episode's NE.

`--baseline REV_OR_PATH`: a checkpoint file, or a git revision whose shipped checkpoint pair is extracted
(`git show REV:hett_uav/assets/hett_default.safetensors` and its .json). It runs as `current` does, in the
same round robin, and the comparison prints each one's episodes/s, decisions an episode (a stop that ends
episodes sooner is part of the speed), decisions/s, SR and the ratios checkpoint / baseline.

Then the share of `current`'s time in the view encoder (`HettModel.encode_visual`: the Darknet and/or the
view path), the rest of the network, rendering, and the rest (timers around each); the view encoder's GFLOP
a decision (the Darknet's from `estimate_flops`, the view path's 2 x `viewpath.view_macs`) and the GFLOP/s
that 20 episodes/s (issue 10) would need at the measured decisions an episode; and the renderer's pyramid
build (once per map) before and after the strided max-pool. Times on a loaded machine are noisy: read the
ratios, measured interleaved in one run.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common  # noqa: E402  (bench/, on sys.path as the script's folder)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="CityNav data root (default: the built-in synthetic city)")
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--episodes", type=int, default=64, help="episodes (batch 64 needs 64 to differ from 16)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2, help="runs of each path (the best is kept)")
    ap.add_argument("--workers", type=int, default=2,
                    help="the `workers` path's processes (`hett-uav eval --workers`; default 2, one per core "
                         "of the 2-core machine issue 10 asks 20 episodes/s of)")
    ap.add_argument("--checkpoint", help="the HETT checkpoint under test (default: the shipped one)")
    ap.add_argument("--baseline", metavar="REV_OR_PATH",
                    help="a checkpoint file, or a git revision whose shipped checkpoint to compare against")
    args = ap.parse_args()
    if args.episodes < 1 or args.repeats < 1 or args.workers < 1:
        ap.error("--episodes, --repeats and --workers must be >= 1")

    from hett_uav.errors import HettError

    try:
        with tempfile.TemporaryDirectory(prefix="bench-eval-speed-") as tmp:
            return run(args, Path(tmp))
    except HettError as exc:
        print(f"bench_eval_speed: {exc}", file=sys.stderr)
        return exc.exit_code


def run(args, tmp: Path) -> int:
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
    ck_path = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
    ck = load_checkpoint(ck_path)
    base_path = _common.checkpoint_at(args.baseline, tmp) if args.baseline else None
    bk = load_checkpoint(base_path) if base_path is not None else None
    bench = Benchmark(ensure_data(args.data))
    tasks = select(bench.tasks(args.split), args.episodes, seed=0)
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
    print(f"checkpoint {ck_path}: {_common.describe_view_encoder(ck.model)}")
    if bk is not None:
        print(f"baseline {args.baseline} ({base_path}): {_common.describe_view_encoder(bk.model)}")

    def run_path(model_ck, batch: int, fuse: bool, workers: int, plain: bool):
        agent = HettAgent(PolicyBatch(model_ck.model, model_ck.policy_config, fuse_darknet=fuse))
        with _plain_computation() if plain else contextlib.nullcontext():
            t = time.perf_counter()
            res = run_episodes(agent, bench, tasks, batch, workers=workers)
            return time.perf_counter() - t, res

    has_darknet = ck.model.darknet is not None
    workers_path = f"{args.workers} workers"
    plain_workers = f"plain, {args.workers} workers"
    paths = [("current", ck, 16, False, 1, False), ("plain", ck, 16, False, 1, True),
             ("batch 64", ck, 64, False, 1, False), (workers_path, ck, 16, False, args.workers, False),
             (plain_workers, ck, 16, False, args.workers, True)]
    if has_darknet:
        paths += [("fused", ck, 16, True, 1, False), ("fused, batch 64", ck, 64, True, 1, False)]
    if bk is not None:
        paths.append(("baseline", bk, 16, False, 1, False))
    best: dict[str, float] = {}
    results: dict[str, list] = {}
    for _ in range(args.repeats):  # round robin, so that a change of the machine's load hits every path
        for name, model_ck, batch, fuse, workers, plain in paths:
            s, res = run_path(model_ck, batch, fuse, workers, plain)
            best[name] = min(best.get(name, float("inf")), s)
            results[name] = res
    base_s, base = best["current"], results["current"]
    print(f"checkpoint under test, best of {args.repeats} runs each, interleaved")
    print(f"{'path':<18}{'episodes/s':>12}{'ratio':>8}   SR %   same trajectory / success, max |NE change| m")
    for name, model_ck, *_ in paths:
        if model_ck is not ck:
            continue
        s, res = best[name], results[name]
        same = sum(a["trajectory"] == b["trajectory"] for a, b in zip(base, res, strict=True))
        succ = sum(a["success"] == b["success"] for a, b in zip(base, res, strict=True))
        dne = max(abs(a["ne_m"] - b["ne_m"]) for a, b in zip(base, res, strict=True))
        print(f"{name:<18}{len(tasks) / s:>12.2f}{base_s / s:>8.2f}{_sr(res):>7.1f}   {same} / {succ} of "
              f"{len(tasks)}, {dne:.2f}")
    if not has_darknet:
        for name in ("fused", "fused, batch 64"):
            print(f"{name:<18}{'n/a':>12}{'n/a':>8}{'n/a':>7}   (no Darknet in this model: nothing to fuse)")

    if bk is not None:
        print(f"checkpoint against baseline (batch 16, as `hett-uav eval`; best of {args.repeats}, interleaved)")
        print(f"{'':<12}{'episodes/s':>12}{'decisions/ep':>14}{'decisions/s':>13}{'SR %':>7}")
        figs = {}
        for label, name in (("checkpoint", "current"), ("baseline", "baseline")):
            dec = _decisions(results[name])
            figs[label] = (len(tasks) / best[name], dec / len(tasks), dec / best[name])
            print(f"{label:<12}{figs[label][0]:>12.2f}{figs[label][1]:>14.2f}{figs[label][2]:>13.1f}"
                  f"{_sr(results[name]):>7.1f}")
        c, b = figs["checkpoint"], figs["baseline"]
        print(f"checkpoint / baseline: episodes/s {c[0] / b[0]:.2f} x, decisions an episode {c[1] / b[1]:.2f} x, "
              f"decisions/s {c[2] / b[2]:.2f} x")

    timers = {"view encoder": 0.0, "network (rest)": 0.0, "render": 0.0}
    policy = PolicyBatch(ck.model, ck.policy_config)
    model = policy.model
    enc, step, rend = model.encode_visual, PolicyBatch._network_step, render.Renderer.render

    def timed_enc(*a, **kw):
        t = time.perf_counter()
        out = enc(*a, **kw)
        timers["view encoder"] += time.perf_counter() - t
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

    model.encode_visual = timed_enc
    PolicyBatch._network_step = timed_step
    render.Renderer.render = timed_render
    try:
        t = time.perf_counter()
        timed = run_episodes(HettAgent(policy), bench, tasks, 16)
        total = time.perf_counter() - t
    finally:
        del model.encode_visual
        PolicyBatch._network_step = step
        render.Renderer.render = rend
    if timers["view encoder"] == 0.0:
        raise RuntimeError("the view encoder timer read 0: PolicyBatch no longer calls HettModel.encode_visual")
    timers["network (rest)"] -= timers["view encoder"]
    rest = total - sum(timers.values())
    print(f"current path, {total:.1f} s: " + ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in timers.items())
          + f", the rest (control, metrics, Python) {100 * rest / total:.0f} %")
    for label, model_ck, res in (("checkpoint", ck, timed), ("baseline", bk, results.get("baseline"))):
        if model_ck is None:
            continue
        flops = _common.view_encoder_flops(model_ck.model)
        gflop = sum(flops.values()) / 1e9
        per_ep = _decisions(res) / len(res)
        parts = " + ".join(f"{k} {v / 1e9:.3f}" for k, v in flops.items() if v) or "none"
        ran = (f"; it ran at {_decisions(timed) * gflop / timers['view encoder']:.1f} GFLOP/s here"
               if model_ck is ck else "")
        note = " (no Darknet in this model)" if model_ck.model.darknet is None else ""
        print(f"{label} view encoder: {parts} = {gflop:.3f} GFLOP a decision{note}; 20 episodes/s at the "
              f"measured {per_ep:.1f} decisions an episode needs {20 * per_ep * gflop:.1f} GFLOP/s for it "
              f"alone{ran}")
    w = len(tasks) / best[workers_path]
    print(f"issue 10 asks >= 20 episodes/s on 2 cores: {workers_path} {w:.2f} episodes/s "
          f"({'met' if w >= 20 else 'not met'} here, {args.threads} thread(s) in `current`); the shortcuts "
          f"{best[plain_workers] / best[workers_path]:.2f} x the plain computation's "
          f"{len(tasks) / best[plain_workers]:.2f}")
    return 0


@contextlib.contextmanager
def _plain_computation():
    """The network without the evaluation's exact shortcuts: the view path's pixel stages over the whole batch,
    every transformer row through the last block, the area pool of torch (forked workers inherit it)."""
    import torch.nn.functional as F

    from hett_uav.policy import model, viewpath

    saved = model.exact_shortcuts, viewpath.exact_shortcuts, viewpath.area_halve
    model.exact_shortcuts = viewpath.exact_shortcuts = lambda: False
    viewpath.area_halve = lambda x, size: F.adaptive_avg_pool2d(x, size)
    try:
        yield
    finally:
        model.exact_shortcuts, viewpath.exact_shortcuts, viewpath.area_halve = saved


def _sr(results) -> float:
    return 100.0 * sum(r["success"] for r in results) / len(results)


def _decisions(results) -> int:
    return sum(len(r["predictions"]) for r in results)


if __name__ == "__main__":
    sys.exit(main())
