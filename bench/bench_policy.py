"""Decision latency (p50/p95) of the HETT Policy on 2 CPU threads, plus parameter and FLOP counts.

    /work/venv/bin/python bench/bench_policy.py [--steps 60] [--full-steps 20] [--batch 8]

Runs the CPU default (HettConfig()) and the full Darknet-53 model (HettConfig.paper()) through
`Policy.step` exactly as evaluation does: episodes of 20 decisions (history grows to 20 entries), then a
new reset. Random weights: latency does not depend on the values. Also times `PolicyBatch` over
`--batch` episodes (decisions per second) and training states per second (forward + backward + AdamW
over 2 episodes x 10 steps). Prints its figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hett_uav.citynav.navmap import NavFrame
from hett_uav.policy.model import HettConfig, HettModel, HettTargets, make_batch
from hett_uav.policy.policy import Policy, PolicyBatch, PolicyConfig
from hett_uav.policy.text import Vocabulary

INSTRUCTION = ("fly to the small red car parked in front of the tall grey building with the flat roof, "
               "next to the parking lot on the north side of the main road")
LANDMARKS = [[(120.0, 200.0), (180.0, 200.0), (180.0, 260.0), (120.0, 260.0)],
             [(250.0, 90.0), (300.0, 95.0), (290.0, 140.0)]]
FRAME = NavFrame(x_min=0.0, y_max=410.0, ground_level_m=10.0)
EPISODE = 20


class _Obs:
    def __init__(self, rng: np.random.Generator):
        self.rgb = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
        self.depth_m = (rng.random((256, 256)) * 60).astype(np.float32)


def _poses(n: int) -> list[tuple[float, float, float, float]]:
    return [(50.0 + 15.0 * (i % EPISODE), 60.0 + 9.0 * (i % EPISODE), 60.0, 0.1 * i) for i in range(n)]


def latency(model: HettModel, steps: int, warmup: int = 5) -> tuple[float, float, float]:
    """p50, p95 of Policy.step and the mean of Policy.reset, in milliseconds."""
    policy = Policy(model, PolicyConfig(stop_threshold=1.0, max_steps=10 ** 6))
    rng = np.random.default_rng(0)
    obs = [_Obs(rng) for _ in range(8)]
    poses = _poses(steps + warmup)
    times, resets = [], []
    for i in range(steps + warmup):
        if i % EPISODE == 0:
            t0 = time.perf_counter()
            policy.reset(INSTRUCTION, LANDMARKS, frame=FRAME)
            resets.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        policy.step(obs[i % len(obs)], poses[i])
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95)), float(np.mean(resets) * 1e3)


def batch_throughput(model: HettModel, batch: int, steps: int) -> float:
    """Decisions per second of PolicyBatch over `batch` episodes."""
    pb = PolicyBatch(model, PolicyConfig(stop_threshold=1.0, max_steps=10 ** 6))
    rng = np.random.default_rng(1)
    obs = [_Obs(rng) for _ in range(batch)]
    pb.reset([INSTRUCTION] * batch, [LANDMARKS] * batch, [FRAME] * batch)
    pb.step(obs, _poses(batch))  # warm-up
    t0 = time.perf_counter()
    for i in range(steps):
        pb.step(obs, _poses(batch + i)[i:])
    return batch * steps / (time.perf_counter() - t0)


def train_throughput(model: HettModel, b: int = 2, t: int = 10, iters: int = 3) -> float:
    """Training states per second: forward + backward + AdamW on (b episodes x t steps) prefixes."""
    rng = np.random.default_rng(2)
    px = model.config.landmark_px
    batch = make_batch(model, [INSTRUCTION] * b, np.zeros((b, px, px), np.float32),
                       rng.integers(0, 256, (b, t, 224, 224, 3), dtype=np.uint8),
                       (rng.random((b, t, 256, 256)) * 60).astype(np.float32),
                       rng.random((b, t, 5)).astype(np.float32), np.ones((b, t), bool))
    ang = torch.rand(b, t)
    targets = HettTargets(torch.rand(b, 2), torch.stack([ang.sin(), ang.cos()], -1), torch.rand(b, t))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model.train()
    elapsed = 0.0
    for i in range(iters + 1):
        t0 = time.perf_counter()
        loss = model(batch, targets).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:
            elapsed += time.perf_counter() - t0
    model.eval()
    return b * t * iters / elapsed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60, help="timed decisions for the CPU default")
    ap.add_argument("--full-steps", type=int, default=20, help="timed decisions for full Darknet-53")
    ap.add_argument("--batch", type=int, default=8, help="episodes in the PolicyBatch throughput run")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    vocab = Vocabulary.build([INSTRUCTION])
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    header = (f"{'model':<22}{'params':>12}{'darknet':>12}{'GFLOP/step':>12}{'p50 ms':>9}{'p95 ms':>9}"
              f"{'reset ms':>10}{'batch dec/s':>13}{'train st/s':>12}")
    print(header)
    for name, cfg, steps in (("cpu default", HettConfig(), args.steps),
                             ("full darknet-53", HettConfig.paper(), args.full_steps)):
        model = HettModel(cfg, vocab).eval()
        flops = model.estimate_flops()
        p50, p95, reset = latency(model, steps)
        tput = batch_throughput(model, args.batch, max(2, steps // 10))
        train = train_throughput(model, iters=3 if steps >= 40 else 1)
        dk = model.num_params() - model.num_params(exclude_darknet=True)
        print(f"{name:<22}{model.num_params() / 1e6:>11.2f}M{dk / 1e6:>11.2f}M{flops['step'] / 1e9:>12.3f}"
              f"{p50:>9.1f}{p95:>9.1f}{reset:>10.1f}{tput:>13.1f}{train:>12.1f}")
    print("target: cpu default p50 < 30 ms per decision on 2 cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
