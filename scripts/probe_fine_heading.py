"""Can the fine stage learn the heading to a described target from the views? A probe, before any ablation run.

The ablations of docs/results.md need a fine stage that finds the target in its view; with the CPU
recipe it is at chance. This trains a fresh network (the recipe's frozen, BN-calibrated Darknet, or a
`--visual-init` / `--darknet-weights` one) on dense near-target walks of the training split
(`train.near_target_walk`: states like the fine stage's, every one labelled by the teacher) and prints
the mean heading error on the walks it trained on and on walks of an unseen split. A held-out error far
below the untrained one (about 80-85 degrees) is what the refinement stage and the history it reads
need before `scripts/run_ablations.sh` can show their effect.

    python scripts/probe_fine_heading.py [--data ROOT] [--walks 600] [--steps 800] [--json OUT]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from hett_uav.errors import HettError
from hett_uav.io import write_json
from hett_uav.policy.train import TrainConfig, Trainer, near_target_walk


def report(row: dict) -> None:
    loss = f" (loss {row['loss']:.4f})" if "loss" in row else ""
    print(f"step {row['steps']:5d}: heading error train {row['train_deg']:5.1f} deg, held-out "
          f"{row['heldout_deg']:5.1f} deg{loss}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="CityNav data root (default: the built-in synthetic city)")
    ap.add_argument("--walks", type=int, default=600, help="training walks (8 states each)")
    ap.add_argument("--steps", type=int, default=800, help="AdamW steps of 16 walks")
    ap.add_argument("--rounds", type=int, default=4, help="how many times to report during training")
    ap.add_argument("--heldout-split", default="val_unseen")
    ap.add_argument("--heldout", type=int, default=150, help="held-out episodes (one walk each)")
    ap.add_argument("--visual-init", default="", help="a `hett-uav pretrain-visual` result")
    ap.add_argument("--darknet-weights", default="", help="a Darknet/YOLOv3 .weights file")
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", dest="json_out", default=None, help="write the figures here")
    a = ap.parse_args(argv)
    if a.walks < 1 or a.steps < 1 or a.rounds < 1 or a.heldout < 1:
        ap.error("--walks, --steps, --rounds and --heldout must be positive")
    if a.rounds > a.steps:
        ap.error(f"--rounds ({a.rounds}) cannot exceed --steps ({a.steps})")
    try:
        torch.set_num_threads(a.threads)
        cfg = TrainConfig(data=a.data, progress=False, lr=a.lr, batch_size=16, seed=a.seed, val_split=a.heldout_split,
                          val_episodes=a.heldout, visual_init=a.visual_init, darknet_weights=a.darknet_weights)
        tr = Trainer(cfg)
        rng = np.random.default_rng(a.seed)
        t0 = time.perf_counter()
        tr.ensure_calibrated(list(range(len(tr.train_tasks))))
        ids = rng.integers(0, len(tr.train_tasks), a.walks)
        tr.buffer = [tr.encode_rollout(tr.train_tasks[ti], int(ti), near_target_walk(tr.train_tasks[ti], rng), "walk")
                     for ti in ids]
        held_tasks = tr.val_tasks  # a.heldout episodes of a.heldout_split, chosen as training validation is
        held = [tr.encode_rollout(t, k, near_target_walk(t, rng), "walk") for k, t in enumerate(held_tasks)]
        seen = tr.buffer[: len(held)]
        rows = [{"steps": 0, "train_deg": tr.heading_error_deg(seen), "heldout_deg": tr.heading_error_deg(held, held_tasks)}]
        print(f"{len(tr.buffer)} training walks, {len(held)} held-out ({a.heldout_split}); encoded in "
              f"{time.perf_counter() - t0:.0f} s")
        report(rows[0])
        done = 0
        for r in range(a.rounds):
            n = a.steps * (r + 1) // a.rounds - done
            losses = tr.train_steps(n, rng)
            done += n
            row = {"steps": done, "loss": float(np.mean(losses[-50:])), "train_deg": tr.heading_error_deg(seen),
                   "heldout_deg": tr.heading_error_deg(held, held_tasks)}
            rows.append(row)
            report(row)
    except HettError as e:
        print(f"probe_fine_heading: {e}", file=sys.stderr)
        return 2
    if a.json_out:
        write_json(a.json_out, {"args": vars(a), "rounds": rows, "seconds": time.perf_counter() - t0}, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
