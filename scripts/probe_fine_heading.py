"""Can the fine stage learn the heading to a described target from the views? A probe, before any ablation run.

The ablations of docs/results.md need a fine stage that finds the target in its view; with the CPU
recipe it is at chance. This trains a fresh network (the recipe's frozen, BN-calibrated Darknet, or a
`--visual-init` / `--darknet-weights` one) on dense near-target walks of the training split
(`train.near_target_walk`: states like the fine stage's, every one labelled by the teacher) and prints
the mean heading error on the walks it trained on and on walks of an unseen split. A held-out error far
below the untrained one (about 80-85 degrees) is what the refinement stage and the history it reads
need before `scripts/run_ablations.sh` can show their effect.

    python scripts/probe_fine_heading.py [--data ROOT] [--walks 600] [--steps 800] [--json OUT]
    python scripts/probe_fine_heading.py --encoder viewpath [--walks 1500] [--steps 3000] [--save VP]
    python scripts/probe_fine_heading.py --view-path-init VP [--walks 600] [--steps 800]

`--encoder viewpath` trains the view path instead, by the training `hett-uav train-viewpath` runs
(`viewpath_train.train_view_path`; `hett_uav/policy/viewpath.py`: 112 px RGB + height
above ground, token-level FiLM, heatmap; its heading is the turn to the heatmap's best cell) on walks of
train_seen and reports it on walks of val_seen (seen maps, held-out targets), val_unseen and test_unseen.
The view path's inputs include, by default, each pixel's similarity to the colour the instruction names and
soft height bands (`--cue`, `viewpath.cue_maps`). `--view-path-init VP` probes HETT itself with that view
path's heatmap as a fine-stage token (`HettConfig.view_path`): the turn HETT's heading head commands.
Every row also gives the error at states >= 8 m from the target (nearer ones are inside the 20 m
success radius whatever the heading).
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
from hett_uav.policy.viewpath_train import ViewPathTrainConfig, error_row, round_line, train_view_path


def report(row: dict) -> None:
    print(round_line(row), flush=True)


def _errors_deg(tr, rollouts, task_list) -> tuple[np.ndarray, np.ndarray]:
    """Per-state heading error (deg) of the HETT network on rollouts, and each state's distance (m)."""
    tr.ensure_features(rollouts, task_list)
    was = tr.model.training
    tr.model.eval()
    errs, dists = [], []
    with torch.no_grad():
        for lo in range(0, len(rollouts), 32):
            chunk = rollouts[lo: lo + 32]
            b, tg = tr.make_batch(chunk, task_list)
            out = tr.model(b)
            e = torch.atan2(tg.heading[..., 0], tg.heading[..., 1]) - out.turn_rad
            errs.append(torch.rad2deg(torch.atan2(torch.sin(e), torch.cos(e)).abs())[b.step_mask].numpy())
            for r in chunk:
                t = (task_list if task_list is not None else tr.train_tasks)[r.task]
                tx, ty = t.target_xy
                dists.append(np.hypot(r.poses[:, 0] - tx, r.poses[:, 1] - ty))
    tr.model.train(was)
    return np.concatenate(errs), np.concatenate(dists)


def probe_darknet_rows(tr, seen, held, held_tasks) -> dict:
    return {**error_row("train", *_errors_deg(tr, seen, None)),
            **error_row("heldout", *_errors_deg(tr, held, held_tasks))}


def probe_viewpath(a) -> tuple[list[dict], dict]:
    """Train the view path on train_seen walks (`viewpath_train.train_view_path`, what `hett-uav
    train-viewpath` runs); rows of heading errors on seen and unseen walks, and the rule's errors on the
    same held-out walks."""
    cfg = ViewPathTrainConfig(data=a.data, out=a.save, walks=a.walks, steps=a.steps, rounds=a.rounds,
                              heldout=a.heldout, batch=a.batch, lr=a.lr, seed=a.seed, threads=a.threads,
                              cue_channels=a.cue, channels=a.channels, label_sigma=a.label_sigma,
                              one_cycle=a.cosine, flip=a.flip, rule=True, rule_only=a.rule_only,
                              save_every_round=True, write_report=False)
    result = train_view_path(cfg)
    return result["rounds"], result["rule"]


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
    ap.add_argument("--view-path-init", default="",
                    help="darknet: HETT with the view path token (a `--encoder viewpath --save` file), frozen")
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", dest="json_out", default=None, help="write the figures here")
    ap.add_argument("--encoder", choices=("darknet", "viewpath"), default="darknet",
                    help="darknet: HETT's network as the recipe builds it; viewpath: the view path heatmap")
    ap.add_argument("--batch", type=int, default=32, help="viewpath: views per AdamW step")
    ap.add_argument("--save", default="", help="viewpath: write the trained view path here (.safetensors)")
    ap.add_argument("--cue", action=argparse.BooleanOptionalAction, default=True,
                    help="viewpath: the parsed colour cue's per-pixel similarity and height bands as input channels")
    ap.add_argument("--flip", action=argparse.BooleanOptionalAction, default=False,
                    help="viewpath: also mirror training batches left-right (half of them)")
    ap.add_argument("--rule-only", action="store_true",
                    help="viewpath: render the held-out walks, print the rule's heading error on them, train nothing")
    ap.add_argument("--channels", type=int, default=16, help="viewpath: conv channels")
    ap.add_argument("--label-sigma", type=float, default=1.0,
                    help="viewpath: spread the target cell's label over its neighbours "
                         "(Gaussian sigma, cells; 0: one-hot)")
    ap.add_argument("--cosine", action=argparse.BooleanOptionalAction, default=True,
                    help="viewpath: one-cycle learning rate (warm-up, cosine decay to the end of --steps)")
    a = ap.parse_args(argv)
    if a.walks < 1 or a.steps < 1 or a.rounds < 1 or a.heldout < 1:
        ap.error("--walks, --steps, --rounds and --heldout must be positive")
    if a.rounds > a.steps:
        ap.error(f"--rounds ({a.rounds}) cannot exceed --steps ({a.steps})")
    if a.encoder == "viewpath":
        torch.set_num_threads(a.threads)
        t0 = time.perf_counter()
        try:
            rows, rule = probe_viewpath(a)
        except HettError as e:
            print(f"probe_fine_heading: {e}", file=sys.stderr)
            return 2
        if a.json_out:
            write_json(a.json_out, {"args": vars(a), "rounds": rows, "rule": rule,
                                    "seconds": time.perf_counter() - t0}, indent=1)
        return 0
    try:
        torch.set_num_threads(a.threads)
        cfg = TrainConfig(data=a.data, progress=False, lr=a.lr, batch_size=16, seed=a.seed, val_split=a.heldout_split,
                          val_episodes=a.heldout, visual_init=a.visual_init, darknet_weights=a.darknet_weights,
                          view_path_init=a.view_path_init)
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
        rows = [{"steps": 0, **probe_darknet_rows(tr, seen, held, held_tasks)}]
        print(f"{len(tr.buffer)} training walks, {len(held)} held-out ({a.heldout_split}); encoded in "
              f"{time.perf_counter() - t0:.0f} s")
        report(rows[0])
        done = 0
        for r in range(a.rounds):
            n = a.steps * (r + 1) // a.rounds - done
            losses = tr.train_steps(n, rng)
            done += n
            row = {"steps": done, "loss": float(np.mean(losses[-50:])),
                   **probe_darknet_rows(tr, seen, held, held_tasks)}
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
