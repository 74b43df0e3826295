"""`hett-uav train-viewpath`: its flags, parsed without importing torch (the work is viewpath_train.train_view_path)."""

from __future__ import annotations

import argparse

from hett_uav.argtypes import non_negative_float, non_negative_int, positive_float, positive_int


def add_arguments(p) -> None:
    p.add_argument("--data", metavar="ROOT", help="CityNav data root (default: the built-in synthetic city)")
    p.add_argument("--train-data", metavar="ROOT", action="append", default=[],
                   help="another data root whose train_seen maps add training walks (repeatable; e.g. `hett-uav "
                        "data synth --seed 7`): more maps, the same --walks in all; vocabulary and held-out walks "
                        "stay --data's")
    p.add_argument("--original", action="store_true",
                   help="walk to the original (noisy) annotations' targets, not the refined ones (as train --original)")
    p.add_argument("--out", default="runs/viewpath.safetensors",
                   help="the view path checkpoint (+ .json report beside it), for `hett-uav train --view-path-init`")
    p.add_argument("--walks", type=positive_int, default=3000, help="near-target walks of train_seen (8 states each)")
    p.add_argument("--steps", type=positive_int, default=600, help="AdamW steps")
    p.add_argument("--rounds", type=positive_int, default=3, help="held-out reports during training")
    p.add_argument("--heldout", type=positive_int, default=150,
                   help="episodes of each of val_seen, val_unseen, test_unseen the errors are read on (one walk each)")
    p.add_argument("--batch-size", type=positive_int, default=32, help="views per step")
    p.add_argument("--lr", type=positive_float, default=3e-3, help="AdamW (peak) learning rate")
    p.add_argument("--seed", type=int, default=0, help="seed of the walks, the initial weights and the batches")
    p.add_argument("--threads", type=non_negative_int, default=0,
                   help="torch CPU threads (0 = torch's default); the weights' last bits depend on the count")
    p.add_argument("--channels", type=positive_int, default=16, help="conv channels")
    p.add_argument("--label-sigma", type=non_negative_float, default=1.0,
                   help="spread the target cell's label over its neighbours (Gaussian sigma, cells; 0: one-hot)")
    p.add_argument("--cue", action=argparse.BooleanOptionalAction, default=True,
                   help="the parsed colour cue's per-pixel similarity and height bands as input channels (default: on)")
    p.add_argument("--one-cycle", action=argparse.BooleanOptionalAction, default=True,
                   help="one-cycle learning rate: warm-up, cosine decay to the end of --steps (default: on)")
    p.add_argument("--flip", action=argparse.BooleanOptionalAction, default=True,
                   help="mirror half the training batches left-right (default: on)")
    p.add_argument("--rule", action="store_true",
                   help="also print the training-free rule's heading error on the same held-out walks")
    p.add_argument("--eval", metavar="CKPT", default=None,
                   help="train nothing: report this trained view path's heading error on the same held-out walks "
                        "(a train-viewpath file, or a HETT checkpoint with a view path, e.g. the shipped default)")
    p.add_argument("--json", metavar="OUT", default=None, help="with --eval: write the report here")


def run(args) -> int:
    from hett_uav.policy.viewpath import ViewPathError
    from hett_uav.policy.viewpath_train import FAR_M, ViewPathTrainConfig, evaluate_view_path, train_view_path

    if args.json and not args.eval:
        raise ViewPathError("--json goes with --eval (training writes its report beside --out)")
    if args.train_data and args.eval:
        raise ViewPathError("--train-data goes with training, not --eval (held-out walks are --data's)")
    cfg = ViewPathTrainConfig(data=args.data, extra_data=tuple(args.train_data), refined=not args.original,
                              out="" if args.eval else args.out,
                              walks=args.walks, steps=args.steps, rounds=args.rounds,
                              heldout=args.heldout, batch=args.batch_size, lr=args.lr, seed=args.seed,
                              threads=args.threads, cue_channels=args.cue, channels=args.channels,
                              label_sigma=args.label_sigma, one_cycle=args.one_cycle, flip=args.flip, rule=args.rule)
    if args.eval:
        from hett_uav.io import write_json
        from hett_uav.policy.viewpath_train import check_writable

        if args.json:
            check_writable(args.json)
        report = evaluate_view_path(args.eval, cfg)
        if args.json:
            write_json(args.json, report, indent=1)
        return 0
    report = train_view_path(cfg)
    last = report["rounds"][-1]
    print(f"wrote {cfg.out} (+ .json): after {last['steps']} steps, heading error on val_unseen "
          f"{last['val_unseen_deg']:.1f} deg (>= {FAR_M:.0f} m: {last['val_unseen_far_deg']:.1f}), test_unseen "
          f"{last['test_unseen_deg']:.1f} deg; `hett-uav train --view-path-init {cfg.out}` loads it")
    return 0
