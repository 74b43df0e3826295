"""`hett-uav pretrain-visual`: its flags, parsed without importing torch (the work is in pretrain.py)."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--data", metavar="ROOT", help="CityNav data root (default: the built-in synthetic city)")
    p.add_argument("--out", default="runs/visual_init.safetensors",
                   help="where the Darknet state goes (+ .json figures)")
    p.add_argument("--views", type=int, default=3000, help="training-map views rendered")
    p.add_argument("--steps", type=int, default=600, help="optimizer steps")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")


def run(args) -> int:
    from hett_uav.policy.pretrain import PretrainConfig, pretrain

    cfg = PretrainConfig(data=args.data, out=args.out, views=args.views, steps=args.steps, batch_size=args.batch_size,
                         lr=args.lr, seed=args.seed, threads=args.threads)
    f = pretrain(cfg)
    a, b = f["before"], f["after"]
    print(f"colour layout on held-out views: precision {a['val_precision']:.2f} -> {b['val_precision']:.2f}, "
          f"recall {a['val_recall']:.2f} -> {b['val_recall']:.2f} ({f['render_s']:.0f} s rendering, "
          f"{f['train_s']:.0f} s training); wrote {cfg.out}")
    return 0
