"""Training the view path (`policy.viewpath`) on near-target walks, and measuring its heading.

    data = render_walks(world, tasks, n_walks, rng, config)          # rendered, labelled walk states
    losses = train_steps(net, opt, data, instructions, n, batch, gen, label_sigma_cells=1.0)
    errs = heading_errors_deg(net, heldout, instructions)            # per-state |turn error|, degrees

Walks are `train.near_target_walk` (states like the fine stage's); each state's label is the target's
heatmap cell and the turn to face it. `scripts/probe_fine_heading.py --encoder viewpath` drives these.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from hett_uav.citynav.geo import wrap_pi
from hett_uav.policy.train import near_target_walk
from hett_uav.policy.viewpath import ViewPath, ViewPathConfig, heading_of, rotate90, target_cell, view_input


@dataclass
class WalkViews:
    """Rendered walk states: views (V, S, S, 4) float16, task index, label turn (rad), cell,
    distance (m)."""

    views: np.ndarray
    task: np.ndarray
    turn_rad: np.ndarray
    cell: np.ndarray
    dist_m: np.ndarray


def render_walks(
    world,
    tasks,
    n_walks: int,
    rng: np.random.Generator,
    config: ViewPathConfig,
    states: int = 8,
    pick_random: bool = True,
) -> WalkViews:
    """n_walks near-target walks (`train.near_target_walk`) over `tasks`, every state rendered and
    labelled with the turn to face the target and its heatmap cell. pick_random False: walk k uses
    tasks[k]."""
    views, task_ids, turns, cells, dists = [], [], [], [], []
    for k in range(n_walks):
        ti = int(rng.integers(len(tasks))) if pick_random else k % len(tasks)
        t = tasks[ti]
        r = world.renderer(t.map_name)
        tx, ty = t.target_xy
        for x, y, z, yaw in near_target_walk(t, rng, n_states=states):
            obs = r.render(x, y, z, yaw)
            half = max(z - t.ground_level_m, 1.0)
            views.append(view_input(obs.rgb, obs.depth_m, half, config.image_px))
            turn = wrap_pi(math.atan2(ty - y, tx - x) - yaw)
            dist = math.hypot(tx - x, ty - y)
            turns.append(turn)
            cells.append(
                target_cell(dist * math.cos(turn), dist * math.sin(turn), half, config.grid)
            )
            task_ids.append(ti)
            dists.append(dist)
    return WalkViews(
        np.stack(views),
        np.asarray(task_ids),
        np.asarray(turns, np.float32),
        np.asarray(cells, np.int64),
        np.asarray(dists, np.float32),
    )


def _batch_tokens(
    net: ViewPath, instructions: Sequence[str], task_ids: np.ndarray
) -> dict[str, torch.Tensor]:
    return net.tokenize([instructions[int(i)] for i in task_ids])


def heading_errors_deg(
    net: ViewPath, data: WalkViews, instructions: Sequence[str], batch: int = 128
) -> np.ndarray:
    """Per-state |turn error| (degrees) of the heatmap's heading against the bearing to the
    target."""
    was = net.training
    net.eval()
    out = []
    with torch.no_grad():
        for lo in range(0, len(data.views), batch):
            v = torch.from_numpy(data.views[lo : lo + batch]).permute(0, 3, 1, 2)
            logits = net(v, _batch_tokens(net, instructions, data.task[lo : lo + batch]))
            e = heading_of(logits, net.config.grid) - torch.from_numpy(
                data.turn_rad[lo : lo + batch]
            )
            out.append(torch.rad2deg(torch.atan2(torch.sin(e), torch.cos(e)).abs()).numpy())
    net.train(was)
    return np.concatenate(out)


def soft_targets(cells: torch.Tensor, grid: int, sigma_cells: float) -> torch.Tensor:
    """(B, G*G) label distributions: a Gaussian of sigma_cells around each target cell (one-hot at 0)."""
    if sigma_cells <= 0:
        return F.one_hot(cells, grid * grid).float()
    r, c = (cells // grid).float()[:, None], (cells % grid).float()[:, None]
    idx = torch.arange(grid * grid)
    rr, cc = (idx // grid).float()[None], (idx % grid).float()[None]
    w = torch.exp(-0.5 * ((rr - r) ** 2 + (cc - c) ** 2) / sigma_cells**2)
    return w / w.sum(1, keepdim=True)


def train_steps(
    net: ViewPath,
    opt: torch.optim.Optimizer,
    data: WalkViews,
    instructions: Sequence[str],
    n_steps: int,
    batch: int,
    gen: torch.Generator,
    label_sigma_cells: float = 0.0,
    schedule=None,
) -> list[float]:
    """n_steps of cross-entropy on the target's cell (states whose target is out of view are
    skipped), each batch rotated by a random multiple of 90 degrees. label_sigma_cells > 0 spreads
    the label over the neighbouring cells (a Gaussian); `schedule` (an LR scheduler) steps after each step."""
    net.train()
    g = net.config.grid
    losses = []
    cells_all = torch.from_numpy(data.cell)
    valid = torch.nonzero(cells_all >= 0).flatten()
    for _ in range(n_steps):
        idx = valid[torch.randint(0, len(valid), (batch,), generator=gen)]
        v = torch.from_numpy(data.views[idx.numpy()]).permute(0, 3, 1, 2).float()
        v, cells = rotate90(v, cells_all[idx], int(torch.randint(0, 4, (1,), generator=gen)), g)
        logits = net(v, _batch_tokens(net, instructions, data.task[idx.numpy()]))
        target = soft_targets(cells, g, label_sigma_cells)
        loss = -(target * F.log_softmax(logits, -1)).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if schedule is not None:
            schedule.step()
        losses.append(float(loss.detach()))
    return losses


def elapsed(t0: float) -> str:
    return f"{time.perf_counter() - t0:.0f} s"
