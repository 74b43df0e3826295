#!/usr/bin/env python3
"""Training and evaluation throughput of HETT (and the MGP baseline) on the built-in city; prints figures.

    python bench/bench_train_eval.py [--data ROOT] [--threads 2] [--episodes 32] [--steps 20]
    python bench/bench_train_eval.py --eval-only [--episodes 64]    # the shipped default and the rule agent

Figures: rollout states/s (teacher-forced and student, incl. rendering and the frozen Darknet),
training samples/s (episode prefixes per second in AdamW steps, and states per second), evaluation
episodes/s batched (16 episodes a step) vs one at a time, for the default CPU network. `--eval-only`:
evaluation episodes/s of the shipped default checkpoint (batch 16 and 64; issue 10 asks for 20) with the
share of time in its Darknet and what 20 episodes/s would need in Darknet GFLOP/s, and of the rule agent.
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
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=32, help="episodes for the rollout and evaluation figures")
    ap.add_argument("--steps", type=int, default=20, help="training steps timed")
    ap.add_argument("--eval-only", action="store_true", help="only the evaluation figures of the shipped agents")
    args = ap.parse_args()
    if args.eval_only:
        return eval_only(args)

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
    print(f"torch threads {torch.get_num_threads()}, HETT default config, "
          f"{tr.model.num_params() / 1e6:.2f} M parameters")
    ids = tr.iteration_tasks(0)

    t = time.perf_counter()
    teacher = tr.teacher_rollouts(ids)
    dt = time.perf_counter() - t
    n = sum(len(r.poses) for r in teacher)
    print(f"teacher-forced rollouts: {n} states in {dt:.1f} s = {n / dt:.1f} states/s "
          "(render + Darknet, incl. BN calibration)")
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
    """Episodes/s of the shipped HETT default and of the rule agent on val_unseen episodes."""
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
    agent, _ = load_agent("hett", None)
    model = agent.policy.model
    darknet = model.darknet
    spent = [0.0]
    started = {}

    def before(module, inputs):
        started["t0"] = time.perf_counter()

    def after(module, inputs, output):
        spent[0] += time.perf_counter() - started.pop("t0")

    darknet.register_forward_pre_hook(before)
    darknet.register_forward_hook(after)
    run_episodes(agent, bench, tasks[:4], batch_size=4)  # warm-up
    gflop = model.estimate_flops()["darknet"] / 1e9
    for batch in (16, 64):
        spent[0] = 0.0
        t = time.perf_counter()
        res = run_episodes(agent, bench, tasks, batch_size=batch)
        dt = time.perf_counter() - t
        calls = sum(len(r["predictions"]) for r in res)
        eps = len(tasks) / dt
        print(f"shipped HETT evaluation, batch {batch:>2}: {eps:.2f} episodes/s ({eps / 20:.2f} x the 20 asked), "
              f"{calls / len(res):.1f} decisions an episode, {calls / dt:.1f} decisions/s, Darknet "
              f"{100 * spent[0] / dt:.0f} % of the time ({gflop:.2f} GFLOP a decision: 20 episodes/s needs "
              f"{20 * calls / len(res) * gflop:.0f} GFLOP/s; it ran at {calls * gflop / max(spent[0], 1e-9):.0f})")
    t = time.perf_counter()
    run_episodes(RuleAgent(), bench, tasks, batch_size=16)
    dt = time.perf_counter() - t
    print(f"rule agent evaluation: {len(tasks) / dt:.2f} episodes/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
