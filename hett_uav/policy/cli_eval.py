"""`hett-uav eval`: score an agent on a split (per difficulty), keep every episode, write JSON.

    hett-uav eval --split val_unseen --agent hett [--checkpoint P] [--json OUT]

HETT without --checkpoint uses the shipped default (`hett_uav/assets/hett_default.safetensors`); the
learned baselines need --checkpoint. Under torchrun the episodes are sharded across ranks and gathered.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path

from hett_uav.argtypes import positive_int
from hett_uav.errors import HettError

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "assets" / "hett_default.safetensors"
HETT_MEMORY = ("off", "model", "colour")  # colour: PolicyConfig.memory "detector" with the rule's detector
AGENTS = ("hett", "mgp", "seq2seq", "cma", "rule", "viewpath", "random", "oracle", "human")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", metavar="ROOT", help="CityNav data root (default: the built-in synthetic city)")
    p.add_argument("--split", required=True, help="val_seen, val_unseen, test_unseen (or train_seen)")
    p.add_argument("--agent", required=True, choices=AGENTS)
    p.add_argument("--checkpoint", metavar="P", help="checkpoint (.safetensors) of a learned agent")
    p.add_argument("--json", metavar="OUT", help="write the full report (summary + every episode) here")
    p.add_argument("--original", action="store_true", help="evaluate on the original annotations, not the refined ones")
    p.add_argument("--episodes", type=int, help="evaluate a seeded subset of this many episodes")
    p.add_argument("--seed", type=int, default=0, help="seed of the subset and of the random agent")
    p.add_argument("--batch-size", type=int, default=16, help="episodes stepped together")
    p.add_argument("--stop-threshold", type=float, help="HETT: override the checkpoint's tuned stop threshold")
    p.add_argument("--memory", metavar="MODE",
                   help="grounding memory (policy/history.py): hett 'off', 'model' (its view path's heatmap, "
                        "else its view attention) or "
                        "'colour' (the rule's detector), default the checkpoint's; rule / viewpath 'on' or 'off' "
                        "(default off)")
    p.add_argument("--fine-turn", choices=("model", "heatmap"),
                   help="HETT: the fine stage's turn from its heading readout ('model', the checkpoint's "
                        "default) or towards its view path's heatmap peak ('heatmap': an ablation of the "
                        "fine stage's transformer)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: measured fastest on a busy 2-core machine, README 'Threads')")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="processes flying the batches, one torch thread each (default 1; one per free core): the "
                        "results are those of one process on one thread")
    p.add_argument("--no-progress", action="store_true")


def load_agent(kind: str, checkpoint: str | None, device: str = "cpu", seed: int = 0,
               stop_threshold: float | None = None, memory: str | None = None, fine_turn: str | None = None):
    """(agent, description of what was loaded) for an agent name and checkpoint."""
    from hett_uav.policy import baselines
    from hett_uav.policy.baseline_models import LEARNED
    from hett_uav.policy.checkpoint import load_checkpoint

    if memory is not None:
        allowed = HETT_MEMORY if kind == "hett" else ("on", "off") if kind in ("rule", "viewpath") else ()
        if memory not in allowed:
            raise HettError(f"--memory {memory!r} does not apply to --agent {kind}"
                            + (f" (one of {', '.join(allowed)})" if allowed else ""))
    rule_memory = memory == "on"

    if kind == "hett":
        from hett_uav.policy.evaluate import HettAgent
        from hett_uav.policy.policy import PolicyBatch

        path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        if not checkpoint and not path.exists():
            raise HettError(f"no --checkpoint given and the shipped default {path} is missing "
                            f"(train it with scripts/train_default.sh)")
        ck = load_checkpoint(path, map_location=device, kind="hett")
        overrides = {"stop_threshold": stop_threshold, "fine_turn": fine_turn,
                     "memory": "detector" if memory == "colour" else memory}
        pcfg = replace(ck.policy_config, **{k: v for k, v in overrides.items() if v is not None})
        detector = None
        if memory == "colour":
            from hett_uav.policy.rule import ColourDetector

            detector = ColourDetector()
        return HettAgent(PolicyBatch(ck.model, pcfg, device, detector=detector)), {
            **hett_description(path, ck, pcfg), "memory_detector": "colour" if detector is not None else None}
    if stop_threshold is not None:
        raise HettError("--stop-threshold applies to --agent hett only")
    if fine_turn is not None:
        raise HettError("--fine-turn applies to --agent hett only")
    if kind == "viewpath":
        from dataclasses import asdict

        from hett_uav.policy.rule import RuleAgent, RuleConfig, ViewPathDetector
        from hett_uav.policy.viewpath import load_viewpath

        if not checkpoint:
            raise HettError("--agent viewpath needs --checkpoint (a view path from "
                            "`hett-uav train-viewpath --out VP`)")
        agent = RuleAgent(RuleConfig(memory=rule_memory), detector=ViewPathDetector(load_viewpath(checkpoint)),
                          name="viewpath")
        return agent, {"checkpoint": str(checkpoint), "rule_config": asdict(agent.config)}
    if kind in LEARNED:
        if not checkpoint:
            raise HettError(f"--agent {kind} needs --checkpoint (train one with `hett-uav train --agent {kind}`)")
        ck = load_checkpoint(checkpoint, map_location=device, kind=kind)
        return baselines.make_agent(kind, ck.model, device), {
            "checkpoint": str(checkpoint), "config": ck.model.config.to_dict(),
            "train_config": ck.meta.get("train_config")}
    if checkpoint:
        raise HettError(f"--agent {kind} takes no checkpoint")
    if kind == "rule":
        from dataclasses import asdict

        from hett_uav.policy.rule import RuleAgent, RuleConfig

        agent = RuleAgent(RuleConfig(memory=rule_memory))
        return agent, {"rule_config": asdict(agent.config)}
    return baselines.make_agent(kind, seed=seed), {}


def hett_description(path, ck, pcfg) -> dict:
    """What a report says about the HETT checkpoint it evaluated, flown with policy config `pcfg`."""
    return {"checkpoint": str(path), "model_config": ck.model.config.to_dict(), "policy_config": pcfg.to_dict(),
            "train_config": ck.meta.get("train_config")}


def check_workers(workers: int, threads: int) -> None:
    """EvalError for --workers > 1 with --threads > 1: each worker runs one torch thread (a forked process
    cannot run a team of OpenMP threads, evaluate.run_episodes)."""
    from hett_uav.policy.evaluate import EvalError

    if workers > 1 and threads != 1:
        raise EvalError(f"--workers {workers} runs one torch thread in each worker; --threads {threads} "
                        f"cannot apply (use --workers alone, one per core)")


def check_split(split: str) -> None:
    """EvalError unless `split` is one of the benchmark's, before anything is loaded."""
    from hett_uav.citynav.layout import SPLITS
    from hett_uav.policy.evaluate import EvalError

    if split not in SPLITS:
        raise EvalError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")


def split_tasks(data: str | None, split: str, original: bool, episodes: int | None, seed: int):
    """(benchmark, the split's tasks or a seeded subset, the report meta that names them); the built-in
    city is generated on first use. EvalError when the split has no episodes."""
    from hett_uav.citynav.cache import ensure_data
    from hett_uav.citynav.tasks import Benchmark, select
    from hett_uav.policy.evaluate import EvalError

    root = ensure_data(data)
    bench = Benchmark(root, refined=not original)
    tasks = select(bench.tasks(split), episodes, seed=seed)
    if not tasks:
        raise EvalError(f"split {split!r} of {root} has no episodes")
    label = str(root) if data else f"built-in synthetic city ({root.name})"  # not this machine's cache path
    return bench, tasks, {"data_root": label, "builtin_city": not data, "refined": not original,
                          "episodes_requested": episodes, "seed": seed}


def run(args) -> int:
    from hett_uav.policy.evaluate import EvalError, evaluate, write_report

    check_split(args.split)
    if args.batch_size < 1:
        raise EvalError(f"--batch-size must be positive, got {args.batch_size}")
    import torch

    if args.threads < 1:
        raise EvalError(f"--threads must be >= 1, got {args.threads}")
    check_workers(args.workers, args.threads)
    if args.json:
        from hett_uav.io import check_writable

        check_writable(args.json, EvalError)  # before the evaluation: a bad path must not cost its minutes
    torch.set_num_threads(args.threads)
    agent, loaded = load_agent(args.agent, args.checkpoint, args.device, args.seed, args.stop_threshold,
                               args.memory, args.fine_turn)
    bench, tasks, data_meta = split_tasks(args.data, args.split, args.original, args.episodes, args.seed)
    rank, world_size = 0, 1
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        if args.workers > 1:
            raise EvalError("--workers applies to one process, not under torchrun (its ranks already share the "
                            "batches)")
        from hett_uav.policy.dagger import init_distributed

        rank, world_size, _ = init_distributed("cpu" if args.device == "cpu" else args.device)
    meta = {**data_meta, "world_size": world_size, "workers": args.workers, **loaded}
    try:
        report = evaluate(agent, bench, tasks, args.split, args.batch_size, progress=not args.no_progress and rank == 0,
                          meta=meta, rank=rank, world_size=world_size, workers=args.workers)
    finally:
        if world_size > 1:
            import torch.distributed as dist

            dist.destroy_process_group()
    if rank != 0:
        return 0
    if args.json:  # before the table: a reader that goes away (`| head`) cannot lose the report
        write_report(args.json, report)
    print(format_summary(report))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def format_summary(report: dict) -> str:
    """The report's table (`citynav.metrics.format_table`): SR, OSR and SPL with their standard errors, then
    how the episodes ended."""
    from hett_uav.citynav.metrics import format_table

    return (f"{report['agent']} on {report['split']} ({report['episodes_per_s']:.2f} episodes/s)\n"
            + format_table(report["summary"]))
