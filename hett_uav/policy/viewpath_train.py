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
    rule_err_deg: np.ndarray | None = None  # (V,) the rule's heading error per state, when rendered with rule


def render_walks(
    world,
    tasks,
    n_walks: int,
    rng: np.random.Generator,
    config: ViewPathConfig,
    states: int = 8,
    pick_random: bool = True,
    rule: bool = False,
) -> WalkViews:
    """n_walks near-target walks (`train.near_target_walk`) over `tasks`, every state rendered and
    labelled with the turn to face the target and its heatmap cell. pick_random False: walk k uses
    tasks[k]. rule True: also the training-free rule's heading error at each state (`rule_heading_rad`)."""
    views, task_ids, turns, cells, dists, rule_errs = [], [], [], [], [], []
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
            if rule:
                pred = rule_heading_rad(t.instruction, obs, half)
                err = 90.0 if pred is None else abs(math.degrees(wrap_pi(pred - turn)))
                rule_errs.append(err)
    return WalkViews(
        np.stack(views),
        np.asarray(task_ids),
        np.asarray(turns, np.float32),
        np.asarray(cells, np.int64),
        np.asarray(dists, np.float32),
        np.asarray(rule_errs, np.float32) if rule else None,
    )


def rule_heading_rad(instruction: str, observation, alt_agl_m: float, prior_sigma_m: float = 25.0) -> float | None:
    """The training-free rule's turn (rad, CCW +) at one view: to the colour + height blob it would fly to
    (`rule.detect`, `rule.pick_blob` with its 25 m prior), None when it finds none or the text has no cue
    (the probe counts those as 90 degrees, a random heading's mean error)."""
    from hett_uav.policy.rule import detect, parse_target, pick_blob

    score = detect(observation.rgb, observation.depth_m, alt_agl_m, parse_target(instruction))
    blob = pick_blob(score, alt_agl_m, prior_sigma_m)
    return None if blob is None else math.atan2(blob[1], blob[0])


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


def mirror(view: torch.Tensor, cells: torch.Tensor, grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror views (B, C, S, S) left-right and their target cells with them (-1 stays -1)."""
    r, c = cells // grid, cells % grid
    return torch.flip(view, dims=(3,)), torch.where(cells >= 0, r * grid + (grid - 1 - c), cells)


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
    flip: bool = False,
) -> list[float]:
    """n_steps of cross-entropy on the target's cell (states whose target is out of view are
    skipped), each batch rotated by a random multiple of 90 degrees. label_sigma_cells > 0 spreads
    the label over the neighbouring cells (a Gaussian); `schedule` (an LR scheduler) steps after each step;
    flip True mirrors each batch left-right with probability 1/2 (the labels with it)."""
    net.train()
    g = net.config.grid
    losses = []
    cells_all = torch.from_numpy(data.cell)
    valid = torch.nonzero(cells_all >= 0).flatten()
    for _ in range(n_steps):
        idx = valid[torch.randint(0, len(valid), (batch,), generator=gen)]
        v = torch.from_numpy(data.views[idx.numpy()]).permute(0, 3, 1, 2).float()
        v, cells = rotate90(v, cells_all[idx], int(torch.randint(0, 4, (1,), generator=gen)), g)
        if flip and bool(torch.randint(0, 2, (1,), generator=gen)):
            v, cells = mirror(v, cells, g)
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
