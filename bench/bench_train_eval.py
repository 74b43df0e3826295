#!/usr/bin/env python3
"""Training and evaluation throughput of HETT (and the MGP baseline) on the built-in city; prints figures.

    python bench/bench_train_eval.py [--data ROOT] [--threads 2] [--episodes 32] [--steps 20]
    python bench/bench_train_eval.py --eval-only [--episodes 64] [--checkpoint CK]   # HETT and the rule agent

Figures: rollout states/s (teacher-forced and student, incl. rendering and the frozen view encoder),
training samples/s (episode prefixes per second in AdamW steps, and states per second), evaluation
episodes/s batched (16 episodes a step) vs one at a time, for the default CPU network (`HettConfig()`).
`--eval-only`: evaluation episodes/s of a HETT checkpoint (`--checkpoint`, default the shipped one; batch 16
and 64; issue 10 asks for 20) with the share of time in its view encoder (`HettModel.encode_visual`: the
Darknet and/or the view path), what 20 episodes/s would need in view encoder GFLOP/s, and of the rule agent.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common  # noqa: E402  (bench/, on sys.path as the script's folder)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="CityNav data root (default: the built-in synthetic city)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=32, help="episodes for the rollout and evaluation figures")
    ap.add_argument("--steps", type=int, default=20, help="training steps timed")
    ap.add_argument("--eval-only", action="store_true", help="only the evaluation figures of the shipped agents")
    ap.add_argument("--checkpoint", help="--eval-only: the HETT checkpoint (default: the shipped one)")
    args = ap.parse_args()
    if args.checkpoint and not args.eval_only:
        ap.error("--checkpoint applies to --eval-only (the other figures train a fresh default network)")
    if args.eval_only:
        from hett_uav.errors import HettError

        try:
            return eval_only(args)
        except HettError as exc:
            print(f"bench_train_eval: {exc}", file=sys.stderr)
            return exc.exit_code

    import numpy as np
    import torch

    from hett_uav.citynav.cache import ensure_data
    from hett_uav.citynav.tasks import Benchmark, select
    from hett_uav.policy.baseline_models import BaselineConfig, build_baseline
    from hett_uav.policy.baselines import MGPAgent
    from hett_uav.policy.evaluate import HettAgent, run_episodes
    from hett_uav.policy.policy import PolicyBatch, PolicyConfig
    from hett_uav.policy.text import Vocabulary
    from hett_uav.policy.train import TrainConfig, Trainer

    torch.set_num_threads(args.threads)
    bench = Benchmark(ensure_data(args.data))
    cfg = TrainConfig(out="/tmp/hett-bench-run", iterations=1, episodes_per_iter=args.episodes, steps_per_iter=0,
                      val_episodes=4, progress=False)
    tr = Trainer(cfg, bench=bench)
    encoder = "Darknet" if tr.model.darknet is not None else "view path"
    print(f"torch threads {torch.get_num_threads()}, HETT default config (view encoder: {encoder}), "
          f"{tr.model.num_params() / 1e6:.2f} M parameters")
    ids = tr.iteration_tasks(0)

    t = time.perf_counter()
    teacher = tr.teacher_rollouts(ids)
    dt = time.perf_counter() - t
    n = sum(len(r.poses) for r in teacher)
    print(f"teacher-forced rollouts: {n} states in {dt:.1f} s = {n / dt:.1f} states/s "
          f"(render + {encoder}{', incl. BN calibration' if tr.model.darknet is not None else ''})")
    t = time.perf_counter()
    student = tr.student_rollouts(ids)
    dt = time.perf_counter() - t
    n = sum(len(r.poses) for r in student)
    print(f"student rollouts (PolicyBatch, 16 episodes a step): {n} states in {dt:.1f} s = {n / dt:.1f} states/s")

    tr.buffer = teacher + student
    tr.train_steps(2, np.random.default_rng(0))  # warm-up
    t = time.perf_counter()
    tr.train_steps(args.steps, np.random.default_rng(1))
    dt = time.perf_counter() - t
    mean_len = np.mean([len(r.poses) for r in tr.buffer])
    sps = args.steps * cfg.batch_size / dt
    print(f"training (batch {cfg.batch_size} rollouts, mean {mean_len:.1f} states): {args.steps / dt:.2f} steps/s, "
          f"{sps:.1f} samples/s, {sps * mean_len:.0f} states/s")
    t = time.perf_counter()
    tr.goal_warmup(args.steps, np.random.default_rng(2))
    dt = time.perf_counter() - t
    print(f"goal warm-up (batch {cfg.goal_warmup_batch}): {args.steps / dt:.2f} steps/s, "
          f"{args.steps * cfg.goal_warmup_batch / dt:.0f} samples/s")

    tasks = select(bench.tasks("val_unseen"), args.episodes, seed=0)
    for batch in (16, 1):
        agent = HettAgent(PolicyBatch(tr.model, PolicyConfig(stop_threshold=1.0)))
        t = time.perf_counter()
        res = run_episodes(agent, bench, tasks, batch_size=batch)
        dt = time.perf_counter() - t
        decisions = sum(len(r["predictions"]) for r in res)
        print(f"HETT evaluation, batch {batch:>2}: {len(tasks) / dt:.2f} episodes/s "
              f"({decisions / dt:.1f} decisions/s, 21 decisions an episode at most)")
    mgp = build_baseline(BaselineConfig(kind="mgp"), Vocabulary.build([t.instruction for t in tasks]))
    t = time.perf_counter()
    run_episodes(MGPAgent(mgp), bench, tasks, batch_size=16)
    dt = time.perf_counter() - t
    print(f"MGP evaluation, batch 16: {len(tasks) / dt:.2f} episodes/s")
    return 0


def eval_only(args) -> int:
    """Episodes/s of a HETT checkpoint (the shipped default unless --checkpoint) and of the rule agent on
    val_unseen episodes."""
    import torch

    from hett_uav.citynav.cache import ensure_data
    from hett_uav.citynav.tasks import Benchmark, select
    from hett_uav.policy.cli_eval import load_agent
    from hett_uav.policy.evaluate import run_episodes
    from hett_uav.policy.rule import RuleAgent

    torch.set_num_threads(args.threads)
    bench = Benchmark(ensure_data(args.data))
    tasks = select(bench.tasks("val_unseen"), args.episodes, seed=0)
    print(f"torch threads {torch.get_num_threads()}, {len(tasks)} val_unseen episodes")
    agent, info = load_agent("hett", args.checkpoint)
    model = agent.policy.model
    flops = _common.view_encoder_flops(model)
    print(f"HETT {info['checkpoint']}: {_common.describe_view_encoder(model)}")
    spent = [0.0]
    encode = model.encode_visual

    def timed_encode(*a, **kw):
        t0 = time.perf_counter()
        out = encode(*a, **kw)
        spent[0] += time.perf_counter() - t0
        return out

    model.encode_visual = timed_encode  # what PolicyBatch calls: the Darknet and/or the view path
    run_episodes(agent, bench, tasks[:4], batch_size=4)  # warm-up
    if spent[0] == 0.0:
        raise RuntimeError("the view encoder timer read 0: PolicyBatch no longer calls HettModel.encode_visual")
    gflop = sum(flops.values()) / 1e9
    for batch in (16, 64):
        spent[0] = 0.0
        t = time.perf_counter()
        res = run_episodes(agent, bench, tasks, batch_size=batch)
        dt = time.perf_counter() - t
        calls = sum(len(r["predictions"]) for r in res)
        eps = len(tasks) / dt
        print(f"HETT evaluation, batch {batch:>2}: {eps:.2f} episodes/s ({eps / 20:.2f} x the 20 asked), "
              f"{calls / len(res):.1f} decisions an episode, {calls / dt:.1f} decisions/s, view encoder "
              f"{100 * spent[0] / dt:.0f} % of the time ({gflop:.2f} GFLOP a decision: 20 episodes/s needs "
              f"{20 * calls / len(res) * gflop:.0f} GFLOP/s; it ran at {calls * gflop / max(spent[0], 1e-9):.0f})")
    t = time.perf_counter()
    run_episodes(RuleAgent(), bench, tasks, batch_size=16)
    dt = time.perf_counter() - t
    print(f"rule agent evaluation: {len(tasks) / dt:.2f} episodes/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
