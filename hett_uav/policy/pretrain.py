"""Self-supervised pretraining of the CPU Darknet on training-map views: the colour layout pretext.

The CPU recipe freezes the visual encoder (each visited state is encoded once); frozen at its random
initialisation, its 7 x 7 features do not show where the instruction's target is (the fine stage's
heading is then at chance, docs/results.md). This gives the encoder something to have learnt without
labels and without downloading weights: for every 32 x 32 pixel cell of a view, which of 64 colour bins
(the RGB cube cut 4 x 4 x 4) cover at least `min_pixels` pixels. That is where the small coloured things
are (a yellow car among grey ones), at the resolution of the feature map the policy attends over.

Views are rendered from the training split only (around its episodes' targets and starts, random yaw,
the fixed 50 m above ground), so nothing of the validation or test maps is seen. The result is the
Darknet's state (weights and batch-norm statistics) in a safetensors file that `hett-uav train
--visual-init PATH` loads before freezing it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hett_uav.errors import HettError
from hett_uav.policy.darknet import Darknet53, calibrate_batch_norm
from hett_uav.policy.model import HettConfig, preprocess_view

COLOUR_BINS = 64  # RGB cube, 4 levels a channel
CELL_PX = 32  # one cell of the 7 x 7 feature map at 224 px


class PretrainError(HettError):
    """A pretraining request that cannot run, or a visual-init file that does not fit the network."""


@dataclass
class PretrainConfig:
    data: str | None = None  # data root; None = the built-in synthetic city
    out: str = "runs/visual_init.safetensors"
    views: int = 3000
    steps: int = 600
    batch_size: int = 16
    lr: float = 2e-3
    min_pixels: int = 8
    spread_m: float = 60.0  # views are centred within this distance of an episode's target or start
    seed: int = 0
    threads: int = 0
    model: dict | None = None  # HettConfig overrides (the Darknet's width, depth and channels)

    def __post_init__(self) -> None:
        if self.views < self.batch_size or self.steps < 1 or self.batch_size < 1 or self.min_pixels < 1:
            raise PretrainError("views >= batch_size >= 1, steps >= 1 and min_pixels >= 1 are required")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise PretrainError(f"lr must be a positive number, got {self.lr}")


def colour_layout(rgb: torch.Tensor, min_pixels: int = 8) -> torch.Tensor:
    """(B, 224, 224, 3) uint8 -> (B, 64, 7, 7) float {0, 1}: bin k covers >= min_pixels pixels of the cell."""
    b, h, w, _ = rgb.shape
    if h % CELL_PX or w % CELL_PX:
        raise PretrainError(f"views must be a multiple of {CELL_PX} px, got {h} x {w}")
    q = (rgb.long() // 64).clamp(max=3)
    bins = q[..., 0] * 16 + q[..., 1] * 4 + q[..., 2]  # (B, H, W) in [0, 64)
    onehot = F.one_hot(bins, COLOUR_BINS).permute(0, 3, 1, 2).float()  # (B, 64, H, W)
    counts = F.avg_pool2d(onehot, CELL_PX) * (CELL_PX * CELL_PX)  # (B, 64, 7, 7)
    return (counts >= min_pixels).float()


class ColourHead(nn.Module):
    """Darknet features (B, C, 7, 7) -> colour-bin logits (B, 64, 7, 7)."""

    def __init__(self, c: int):
        super().__init__()
        self.conv = nn.Conv2d(c, COLOUR_BINS, 1)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return self.conv(f)


def sample_poses(tasks, n: int, spread_m: float, rng: np.random.Generator) -> list[tuple[str, tuple]]:
    """n (map, pose) pairs near the tasks' targets and starts, random yaw, at each task's flying height."""
    out = []
    for i in rng.integers(0, len(tasks), size=n):
        t = tasks[int(i)]
        cx, cy = t.target_xy if rng.random() < 0.7 else t.start[:2]
        r, a = spread_m * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
        out.append((t.map_name, (cx + r * math.cos(a), cy + r * math.sin(a), t.start[2],
                                 rng.uniform(-math.pi, math.pi))))
    return out


def pretrain(cfg: PretrainConfig, bench=None, log=print) -> dict:
    """Render views, fit Darknet + a 1x1 head to the colour layout, write the Darknet state. Returns figures."""
    from safetensors.torch import save

    from hett_uav.citynav.tasks import Benchmark
    from hett_uav.io import write_bytes, write_json

    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    if bench is None:
        from hett_uav.citynav.cache import ensure_data

        bench = Benchmark(ensure_data(cfg.data))
    tasks = bench.tasks("train_seen")
    if not tasks:
        raise PretrainError("no training episodes to render views around")
    mc = HettConfig(**(cfg.model or {}))
    net = Darknet53(4, mc.darknet_width, mc.darknet_depth, mc.visual_channels)
    head = ColourHead(mc.visual_channels)
    t0 = time.perf_counter()
    views, targets = [], []
    for map_name, pose in sample_poses(tasks, cfg.views, cfg.spread_m, rng):
        obs = bench.renderer(map_name).render(*pose)
        rgb = torch.from_numpy(obs.rgb).unsqueeze(0)
        views.append(preprocess_view(rgb, torch.from_numpy(obs.depth_m).unsqueeze(0)).half())
        targets.append(colour_layout(rgb, cfg.min_pixels).bool())
    x_all, y_all = torch.cat(views), torch.cat(targets)
    render_s = time.perf_counter() - t0
    n_val = max(cfg.batch_size, cfg.views // 10)
    x_val, y_val, x_tr, y_tr = x_all[:n_val], y_all[:n_val], x_all[n_val:], y_all[n_val:]
    pos_weight = ((1 - y_tr.float().mean((0, 2, 3))) / y_tr.float().mean((0, 2, 3)).clamp(min=1e-3)).clamp(1.0, 50.0)
    params = list(net.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.01)

    def bce(logits, y):
        return F.binary_cross_entropy_with_logits(logits, y.float(), pos_weight=pos_weight.view(1, -1, 1, 1))

    def val_figures():
        net.eval()
        head.eval()
        with torch.no_grad():
            logits = torch.cat([head(net(x_val[i: i + 64].float())) for i in range(0, n_val, 64)])
        net.train()
        head.train()
        pred, y = logits > 0, y_val
        tp = float((pred & y).sum())
        return {"val_loss": float(bce(logits, y)),
                "val_precision": tp / max(1.0, float(pred.sum())), "val_recall": tp / max(1.0, float(y.sum()))}

    before = val_figures()
    t1 = time.perf_counter()
    losses = []
    for step in range(cfg.steps):
        idx = torch.from_numpy(rng.choice(len(x_tr), size=cfg.batch_size, replace=False))
        loss = bce(head(net(x_tr[idx].float())), y_tr[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if log is not None and (step + 1) % max(1, cfg.steps // 5) == 0:
            log(f"pretrain step {step + 1}/{cfg.steps}: loss {np.mean(losses[-20:]):.4f}", flush=True)
    calibrate_batch_norm(net, x_tr[:512])  # the statistics the frozen encoder will run with
    after = val_figures()
    figures = {"config": asdict(cfg), "views": cfg.views, "render_s": render_s, "train_s": time.perf_counter() - t1,
               "loss_first": float(np.mean(losses[: min(20, len(losses) // 2 or 1)])),
               "loss_last": float(np.mean(losses[-20:])),
               "before": before, "after": after}
    out = Path(cfg.out)
    if out.suffix != ".safetensors":
        raise PretrainError(f"--out {out} must end in .safetensors")
    out.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in net.state_dict().items()}
    darknet = {"width": mc.darknet_width, "depth": list(mc.darknet_depth), "channels": mc.visual_channels}
    write_bytes(out, save(state, metadata={"format": "hett-visual-init", "darknet": json.dumps(darknet)}))
    write_json(out.with_suffix(".json"), figures, indent=1)
    return figures


def load_visual_init(net: Darknet53, path: str | Path) -> None:
    """Load a `pretrain` result into a Darknet of the same shape; a mismatch is a PretrainError."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        state = load_file(str(path))
    except (OSError, SafetensorError) as e:
        raise PretrainError(f"cannot read visual init {path}: {e}") from e
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise PretrainError(f"visual init {path} does not fit this network's Darknet: {str(e)[:300]}") from e
