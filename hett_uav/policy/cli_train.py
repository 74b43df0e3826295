"""`hett-uav train`: DAgger training of HETT (default) or of a learned baseline (MGP, Seq2Seq, CMA).

Multi-process / multi-GPU: `torchrun --nproc_per_node N -m hett_uav.cli train ...` (gloo on CPU,
nccl on GPU). Settings: dataclass defaults, then `--config FILE` (JSON/YAML of TrainConfig fields),
then the flags given here, then `--model key=value` / `--policy key=value` overrides.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hett_uav.errors import HettError

_FLAGS = {  # flag dest -> TrainConfig / BaselineTrainConfig field (both extend dagger.LoopConfig)
    "data": "data", "out": "out", "iterations": "iterations", "episodes_per_iter": "episodes_per_iter",
    "steps_per_iter": "steps_per_iter", "batch_size": "batch_size", "lr": "lr", "seed": "seed",
    "val_split": "val_split", "val_episodes": "val_episodes", "goal_warmup": "goal_warmup_steps",
    "goal_aux": "goal_aux_batch",
    "ema": "ema_decay",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agent", choices=("hett", "mgp", "seq2seq", "cma"), default="hett", help="what to train")
    p.add_argument("--data", metavar="ROOT", help="CityNav data root (default: the built-in synthetic city)")
    p.add_argument("--out", metavar="DIR", help="run folder for checkpoints and train_log.json (default runs/AGENT)")
    p.add_argument("--config", metavar="FILE", help="JSON or YAML file of training settings")
    p.add_argument("--original", action="store_true",
                   help="train on the original (noisy) annotations, not the refined ones")
    p.add_argument("--iterations", type=int, help="DAgger iterations")
    p.add_argument("--episodes-per-iter", type=int, help="training episodes rolled out per iteration")
    p.add_argument("--steps-per-iter", type=int, help="optimizer steps per iteration")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float, help="AdamW learning rate (HETT default 1e-4)")
    p.add_argument("--seed", type=int)
    p.add_argument("--goal-warmup", type=int,
                   help="HETT / MGP: goal warm-up steps on translated problems before DAgger")
    p.add_argument("--goal-aux", type=int, metavar="N",
                   help="HETT: N translated goal problems added to every DAgger step's loss "
                        "(keeps the warm-up's goal skill)")
    p.add_argument("--ema", type=float, metavar="DECAY",
                   help="roll out, validate and keep a moving average of the weights (e.g. 0.98; 0 = off)")
    p.add_argument("--val-split", choices=("val_seen", "val_unseen"), help="split that picks the best checkpoint")
    p.add_argument("--val-episodes", type=int, help="validation episodes per iteration (0 = all)")
    p.add_argument("--device", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--threads", type=int,
                   help="torch CPU threads (default 1: measured fastest on a busy 2-core machine, README 'Threads')")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.safetensors")
    p.add_argument("--train-visual", action="store_true", help="train the Darknet encoder end to end (slow on CPU)")
    p.add_argument("--visual-init", metavar="PATH",
                   help="HETT: Darknet state from `hett-uav pretrain-visual`, loaded before the encoder is frozen")
    p.add_argument("--darknet-weights", metavar="PATH", help="Darknet/YOLOv3 .weights for the visual encoder")
    p.add_argument("--view-path-init", metavar="PATH",
                   help="HETT: a trained view path (`hett-uav train-viewpath`'s file, or a HETT checkpoint's) whose "
                        "heatmap the fine stage reads (model view_path on; frozen with the Darknet)")
    p.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                   help="network config override (HettConfig field, e.g. history_grid=3; for a baseline a "
                        "BaselineConfig field, e.g. d=64); repeatable")
    p.add_argument("--policy", action="append", default=[], metavar="KEY=VALUE",
                   help="control rule override (PolicyConfig field); repeatable")
    p.add_argument("--install", metavar="PATH", help="copy the best checkpoint (and its .json) to PATH.safetensors")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def parse_overrides(items: list[str], what: str) -> dict:
    """["a=1", "b=true", "c=x"] -> {"a": 1, "b": True, "c": "x"} (values parsed as JSON when they can be)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise HettError(f"--{what} expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _settings(args) -> dict:
    from hett_uav.policy.dagger import load_config_file

    d = load_config_file(args.config) if args.config else {}
    for dest, fld in _FLAGS.items():
        v = getattr(args, dest)
        if v is not None:
            d[fld] = v
    if args.original:
        d["refined"] = False
    if args.no_progress:
        d["progress"] = False
    d.setdefault("out", f"runs/{args.agent}")
    model = parse_overrides(args.model, "model")
    if model:
        d["model"] = {**d.get("model", {}), **model}
    return d


def install(best: Path, dest: str) -> Path:
    """Copy a checkpoint pair to dest (.safetensors added when missing), staged as a save is."""
    from hett_uav.policy.checkpoint import copy_checkpoint

    dst = Path(dest)
    if dst.suffix != ".safetensors":
        dst = dst.with_suffix(".safetensors")
    return copy_checkpoint(best, dst)


def run(args) -> int:
    d = _settings(args)
    if args.device is not None:
        d["device"] = args.device
    d["threads"] = args.threads if args.threads is not None else d.get("threads") or 1
    if args.resume:
        d["resume"] = True
    if args.agent == "hett":
        from hett_uav.policy.train import TrainConfig, train

        if args.train_visual:
            d["freeze_visual"] = False
        if args.darknet_weights:
            d["darknet_weights"] = args.darknet_weights
        if args.visual_init:
            d["visual_init"] = args.visual_init
        if args.view_path_init:
            d["view_path_init"] = args.view_path_init
        policy = parse_overrides(args.policy, "policy")
        if policy:
            d["policy"] = {**d.get("policy", {}), **policy}
        result = train(TrainConfig.from_dict(d))
    else:
        from hett_uav.policy.baselines import BaselineTrainConfig, train_baseline

        for flag in ("train_visual", "darknet_weights", "visual_init", "view_path_init"):
            if getattr(args, flag):
                raise HettError(f"--{flag.replace('_', '-')} applies to --agent hett only")
        if args.policy:
            raise HettError("--policy applies to --agent hett only")
        d["kind"] = args.agent
        if args.agent != "mgp" and d.get("goal_warmup_steps"):
            raise HettError("--goal-warmup applies to --agent hett and mgp only")
        if d.get("goal_aux_batch"):
            raise HettError("--goal-aux applies to --agent hett only")
        d.pop("goal_aux_batch", None)
        unknown = sorted(set(d) - set(BaselineTrainConfig.__dataclass_fields__))
        if unknown:
            raise HettError(f"unknown settings for {args.agent}: {unknown}")
        result = train_baseline(BaselineTrainConfig(**d))
    best = Path(result["best"])
    print(f"best {args.agent} checkpoint: {best} (validation SR {result['best_sr_pct']:.1f}%)")
    if args.install:
        if not best.exists():
            raise HettError(f"no best checkpoint at {best} to install")
        print(f"installed as {install(best, args.install)}")
    return 0
