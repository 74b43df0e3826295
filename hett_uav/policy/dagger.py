"""The parts of DAgger training that HETT's `Trainer` and the baselines' `BaselineTrainer` share.

* rollout collection: `teacher_forced_poses` (the demonstration's states) and `fly_students`,
  which flies the learner (a `NavAgent`) over training Tasks through `citynav.env.fly_batch`, the
  flight logic evaluation and `CityNavEnv` use, in batches;
* batching: `draw_batch`, the buffer rows a training step uses (seeded, without replacement);
* `shifted_goal_sample`: the translation augmentation of the goal problem (both goal warm-ups);
* `WeightAverage`: an exponential moving average of the trained weights, applied for rollouts,
  validation and the kept checkpoint, saved as plain tensors for resuming;
* `BestKeeper`: model selection on validation (`evaluate.better_validation`);
* checkpoint files: both write `checkpoint.write_pair` pairs (safetensors + JSON sidecar, staged).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch
import torch.nn as nn

from hett_uav.citynav.env import Flight, fly_batch
from hett_uav.citynav.geo import Pose, wrap_pi
from hett_uav.citynav.tasks import Benchmark, NavAgent, Task
from hett_uav.policy.evaluate import better_validation


def teacher_forced_poses(task: Task, spacing_m: float = 50.0, max_states: int = 20) -> list[Pose]:
    """The demonstration's states: the start, then the reference path every `spacing_m` of arc
    length and its end, facing the direction of travel; at most `max_states` (evenly thinned, ends
    kept)."""
    path = np.asarray(task.reference_path(), dtype=np.float64)
    z = task.start[2]
    seg = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(arc[-1])
    marks = list(np.arange(spacing_m, total, spacing_m)) + ([total] if total > 1e-6 else [])
    poses: list[Pose] = [task.start]
    for s in marks:
        x = float(np.interp(s, arc, path[:, 0]))
        y = float(np.interp(s, arc, path[:, 1]))
        px, py = poses[-1][0], poses[-1][1]
        yaw = math.atan2(y - py, x - px) if math.hypot(x - px, y - py) > 1e-6 else poses[-1][3]
        poses.append((x, y, z, wrap_pi(yaw)))
    if len(poses) > max_states:
        keep = np.unique(np.round(np.linspace(0, len(poses) - 1, max_states)).astype(int))
        poses = [poses[i] for i in keep]
    return poses


def shifted_goal_sample(task: Task, rng: np.random.Generator, margin: float = 0.02):
    """Translation augmentation of the goal problem: the named landmarks and the target moved
    together by one random offset that keeps them inside the frame. Returns (landmark polygons,
    goal (u, v))."""
    fr = task.frame
    pts = [fr.xy_to_unit(x, y) for poly in task.landmarks for (x, y) in poly] + [
        fr.xy_to_unit(*task.target_xy)
    ]
    uv = np.clip(np.array(pts, dtype=np.float64), -1.0, 2.0)
    lo, hi = margin - uv.min(0), (1.0 - margin) - uv.max(0)
    off = np.where(hi > lo, rng.uniform(np.minimum(lo, hi), np.maximum(lo, hi)), 0.0)
    dx, dy = off[0] * fr.size_m, -off[1] * fr.size_m
    polys = [[(x + dx, y + dy) for (x, y) in poly] for poly in task.landmarks]
    goal = np.clip(
        np.array(fr.xy_to_unit(task.target_xy[0] + dx, task.target_xy[1] + dy)), 0.0, 1.0
    )
    return polys, goal.astype(np.float32)


def fly_students(
    agent: NavAgent, bench: Benchmark, tasks: Sequence[Task], batch_size: int = 16
) -> list[Flight]:
    """The learner's own rollouts of `tasks`, `batch_size` episodes in lock step, in task order."""
    tasks = list(tasks)
    out: list[Flight] = []
    for lo in range(0, len(tasks), batch_size):
        out.extend(fly_batch(agent, bench, tasks[lo : lo + batch_size]))
    return out


def draw_batch(n_buffer: int, batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """The buffer rows one training step uses: min(batch_size, n_buffer) distinct indices."""
    return rng.choice(n_buffer, size=min(batch_size, n_buffer), replace=False)


class WeightAverage:
    """Exponential moving average of a model's trained (requires_grad) weights; decay 0 = off.

    Started by the first `update` (the average begins where the weights are then); `applied(model)`
    swaps the average in for a block and restores the raw weights after it."""

    def __init__(self, decay: float):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"a moving-average decay must be in [0, 1), got {decay}")
        self.decay = float(decay)
        self.tensors: dict[str, torch.Tensor] | None = None

    @property
    def started(self) -> bool:
        return self.tensors is not None

    def update(self, model: nn.Module) -> None:
        if not self.decay:
            return
        trained = {n: p.detach() for n, p in model.named_parameters() if p.requires_grad}
        if self.tensors is None:
            self.tensors = {n: t.clone() for n, t in trained.items()}
            return
        with torch.no_grad():
            for n, t in trained.items():
                self.tensors[n].lerp_(t, 1.0 - self.decay)

    @contextlib.contextmanager
    def applied(self, model: nn.Module) -> Iterator[None]:
        if self.tensors is None:
            yield
            return
        params = dict(model.named_parameters())
        saved = {n: params[n].detach().clone() for n in self.tensors}
        with torch.no_grad():
            for n, t in self.tensors.items():
                params[n].copy_(t)
        try:
            yield
        finally:
            with torch.no_grad():
                for n, t in saved.items():
                    params[n].copy_(t)

    def state(self, prefix: str = "ema/") -> dict[str, torch.Tensor]:
        """The average as checkpoint extra tensors (empty before the first update)."""
        return {f"{prefix}{n}": t for n, t in (self.tensors or {}).items()}

    def load(
        self, tensors: dict[str, torch.Tensor], device: torch.device | str, prefix: str = "ema/"
    ) -> None:
        """Restore from checkpoint extra tensors written by `state`."""
        found = {k[len(prefix) :]: v.to(device) for k, v in tensors.items() if k.startswith(prefix)}
        self.tensors = found or None


class BestKeeper:
    """Model selection over validations: the higher SR, at equal SR the lower NE."""

    def __init__(self, sr_pct: float = -1.0, ne_m: float = math.inf):
        self.sr_pct, self.ne_m = float(sr_pct), float(ne_m)

    def offer(self, sr_pct: float, ne_m: float) -> bool:
        """Whether this validation is the best so far (and remember it if so)."""
        if not better_validation(sr_pct, ne_m, self.sr_pct, self.ne_m):
            return False
        self.sr_pct, self.ne_m = float(sr_pct), float(ne_m)
        return True
