"""`hett-uav tune-stop`: choose a HETT checkpoint's stop threshold on a whole validation split.

    hett-uav tune-stop --checkpoint runs/hett_default/best.safetensors [--split val_unseen] [--install P]

One evaluation that never stops on progress (threshold 1) gives every threshold's result exactly
(`evaluate.truncate_at_threshold`); the one-standard-error rule (`evaluate.one_se_stop_threshold`) picks
among them. Training tunes the threshold on its few validation episodes (96 in the recipe) by SR alone,
whose best is then often a threshold that never fires; the whole split's standard error is small enough
to tell which stops cost success. The checkpoint is saved again with the chosen threshold and the table in
its metadata (`stop_tuning`), in place unless --out is given; --install also copies the tuned pair there.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from hett_uav.argtypes import positive_int, share
from hett_uav.errors import HettError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, metavar="P", help="the HETT checkpoint (.safetensors) to tune")
    p.add_argument("--data", metavar="ROOT", help="CityNav data root (default: the built-in synthetic city)")
    p.add_argument("--split", default="val_unseen", help="the validation split the threshold is chosen on")
    p.add_argument("--episodes", type=positive_int, help="a seeded subset of this many episodes (default: all)")
    p.add_argument("--original", action="store_true", help="the original annotations, not the refined ones")
    p.add_argument("--out", metavar="P", help="write the tuned checkpoint here (default: over --checkpoint)")
    p.add_argument("--install", metavar="P", help="also copy the tuned checkpoint pair to P")
    p.add_argument("--json", metavar="OUT", help="write the threshold-1 evaluation report here")
    p.add_argument("--batch-size", type=positive_int, default=16, help="episodes stepped together")
    p.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="processes flying the batches, one torch thread each (as `hett-uav eval --workers`)")
    p.add_argument("--min-stop-share", type=share, default=0.5, metavar="F",
                   help="only thresholds whose stop ends more than this fraction of their successes take part "
                        "(default 0.5: most of them; 0: every threshold), and only those whose SR is within "
                        "2 SE of the best threshold's; none is: every threshold takes part")
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    import torch

    from hett_uav.policy.checkpoint import copy_checkpoint, load_checkpoint, save_checkpoint
    from hett_uav.policy.cli_eval import (
        DEFAULT_CHECKPOINT,
        check_split,
        check_workers,
        hett_description,
        split_tasks,
    )
    from hett_uav.policy.evaluate import (
        DEFAULT_THRESHOLDS,
        STOP_MAX_COST_SE,
        HettAgent,
        evaluate,
        one_se_stop_threshold,
        stop_share,
        tune_stop_threshold,
        write_report,
    )
    from hett_uav.policy.policy import PolicyBatch

    check_split(args.split)
    check_workers(args.workers, args.threads)
    if args.out is None and Path(args.checkpoint).resolve() == DEFAULT_CHECKPOINT:
        raise HettError(f"--checkpoint {args.checkpoint} is the shipped checkpoint: tuning it in place would rewrite "
                        f"the installed package; give --out P for the tuned copy")
    for flag in ("out", "install"):
        value = getattr(args, flag)
        if value is not None and not value.endswith(".safetensors"):
            raise HettError(f"--{flag} {value}: a checkpoint path must end in .safetensors")
    if args.json:
        from hett_uav.io import check_writable

        check_writable(args.json, HettError)  # before the evaluation, not after the checkpoint is rewritten
    torch.set_num_threads(args.threads)
    ck = load_checkpoint(args.checkpoint, kind="hett")
    never_stops = replace(ck.policy_config, stop_threshold=1.0)
    agent = HettAgent(PolicyBatch(ck.model, never_stops))
    bench, tasks, data_meta = split_tasks(args.data, args.split, args.original, args.episodes, seed=0)
    report = evaluate(agent, bench, tasks, args.split, args.batch_size, progress=not args.no_progress,
                      meta={**data_meta, "world_size": 1, "workers": args.workers,
                            **hett_description(args.checkpoint, ck, never_stops)}, workers=args.workers)
    _, table = tune_stop_threshold(report["episodes"], DEFAULT_THRESHOLDS)
    chosen = one_se_stop_threshold(table, args.min_stop_share)
    # with no minimum every threshold takes part by design: nothing to meet
    share_met = not args.min_stop_share or stop_share(table[chosen]) > args.min_stop_share
    print(format_table(table, chosen, args.split, args.min_stop_share))
    if not share_met:
        print(f"no threshold within {STOP_MAX_COST_SE:g} SE of the best SR has a stop that ends more than "
              f"{args.min_stop_share:.0%} of its successes: chosen among all")
    before = ck.policy_config.stop_threshold
    pcfg = replace(ck.policy_config, stop_threshold=chosen)
    tuning = {"split": args.split, "episodes": len(tasks), "refined": not args.original,
              "rule": "one standard error (evaluate.one_se_stop_threshold)", "stop_threshold": chosen,
              "min_stop_share": args.min_stop_share, "max_cost_se": STOP_MAX_COST_SE,
              "min_stop_share_met": share_met,
              "previous_stop_threshold": before,
              "table": {f"{th:.2f}": {k: row[k] for k in ("sr_pct", "sr_se_pct", "spl_pct", "ne_m", "end_reasons")}
                        for th, row in table.items()}}
    out = save_checkpoint(args.out or args.checkpoint, ck.model, pcfg, {**ck.meta, "stop_tuning": tuning},
                          ck.extra_tensors)
    print(f"stop threshold {before:.2f} -> {chosen:.2f}; wrote {out}")
    if args.install:
        print(f"installed as {copy_checkpoint(out, args.install)}")
    if args.json:  # last: a script waiting for the report finds the tuned checkpoint in place
        write_report(args.json, report)
    return 0


def format_table(table: dict[float, dict], chosen: float, split: str, min_stop_share: float = 0.0) -> str:
    """One line a threshold: SR with its standard error, SPL, stops and successes by the stop."""
    from hett_uav.policy.evaluate import STOP_MAX_COST_SE, successes

    n = next(iter(table.values()))["n"]
    among = (f" among those whose stop ends > {min_stop_share:.0%} of their successes and whose SR is within "
             f"{STOP_MAX_COST_SE:g} SE of the best" if min_stop_share else "")
    lines = [f"stop thresholds on {split} ({n} episodes); * = chosen (best SPL within one SE of the best SR{among})",
             "threshold   SR % +- SE   SPL %   stops   successes by stop / successes"]
    for th in sorted(table):
        row = table[th]
        ends = row["end_reasons"]
        succ = successes(row)
        mark = "*" if th == chosen else " "
        lines.append(f"{mark} {th:.2f}   {row['sr_pct']:6.2f} +- {row['sr_se_pct']:4.2f}  {row['spl_pct']:6.2f}"
                     f"   {ends['stop']:5d}   {ends['successes_by_stop']:5d} / {succ}")
    return "\n".join(lines)
