#!/usr/bin/env python3
"""Training and evaluation throughput of HETT (and the MGP baseline) on the built-in city; prints figures.

    python bench/bench_train_eval.py [--data ROOT] [--threads 2] [--episodes 32] [--steps 20]

Figures: rollout states/s (teacher-forced and student, incl. rendering and the frozen Darknet),
training samples/s (episode prefixes per second in AdamW steps, and states per second), evaluation
episodes/s batched (16 episodes a step) vs one at a time, for the default CPU network.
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
    args = ap.parse_args()

    import numpy as np
    import torch

    from hett_uav.citynav.cache import ensure_data
    from hett_uav.policy.baselines import BaselineConfig, MGPAgent, build_baseline
    from hett_uav.citynav.tasks import Benchmark, select
    from hett_uav.policy.evaluate import HettAgent, run_episodes
    from hett_uav.policy.policy import PolicyBatch, PolicyConfig
    from hett_uav.policy.text import Vocabulary
    from hett_uav.policy.train import Trainer, TrainConfig

    torch.set_num_threads(args.threads)
    bench = Benchmark(ensure_data(args.data))
    cfg = TrainConfig(out="/tmp/hett-bench-run", iterations=1, episodes_per_iter=args.episodes, steps_per_iter=0,
                      val_episodes=4, progress=False)
    tr = Trainer(cfg, bench=bench)
    print(f"torch threads {torch.get_num_threads()}, HETT default config, {tr.model.num_params() / 1e6:.2f} M parameters")
    ids = tr.iteration_tasks(0)

    t = time.perf_counter()
    teacher = tr.teacher_rollouts(ids)
    dt = time.perf_counter() - t
    n = sum(len(r.poses) for r in teacher)
    print(f"teacher-forced rollouts: {n} states in {dt:.1f} s = {n / dt:.1f} states/s (render + Darknet, incl. BN calibration)")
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


if __name__ == "__main__":
    sys.exit(main())
