"""DAgger training: the one loop every learned policy (HETT and the baselines) trains with.

HETT (`train.Trainer`) and the baselines MGP, Seq2Seq and CMA (`baselines.BaselineTrainer`) are
`DaggerTrainer`s that supply only what differs.

Per iteration (`DaggerTrainer.run_iteration`), for a fresh seeded draw of training episodes:
  1. teacher rollouts (the demonstration's states; cached per task) and, from `student_from_iteration`
     on, student rollouts: the learner flies the episodes through `fly_students` (`citynav.env.fly_batch`,
     the flight logic of the evaluator and `CityNavEnv`); both join the aggregated buffer;
  2. `steps_per_iter` AdamW steps on batches drawn from the buffer (`draw_batch`), the model's own loss,
     gradient clipping, the weights' moving average (`WeightAverage`) updated after each step;
  3. validation on `val_split` through `evaluate` (sharded over DDP ranks), model selection
     (`BestKeeper`: higher SR, then lower NE), `best.safetensors` (the averaged weights when on) and
     `last.safetensors` (raw weights, optimizer state, the buffer's poses and the average, for
     `resume`), both in the one checkpoint format (`checkpoint.save_checkpoint`), and `train_log.json`.
An optional goal warm-up (`goal_warmup_steps`) runs before the first iteration. Randomness is seeded per
(seed, iteration, rank), so a resumed run draws what the uninterrupted one would have.

What a model supplies (the methods a subclass overrides): `build_model`, `teacher_rollout`,
`student_agent` / `student_rollout`, `prepare_features` (its feature prep: what it caches per state),
`batch_loss`, optionally `warmup_loss`, `validation_agent` / `score_validation` and the hooks that carry
its own state through checkpoints. No module is swapped at run time: cached features reach a model
through its own interface.

Also here: `teacher_forced_poses`, `shifted_goal_sample` (the goal problem's translation augmentation,
both goal warm-ups), `init_distributed` (torchrun: gloo on CPU, nccl on GPU) and `run_training`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from hett_uav.citynav.env import Flight, fly_batch
from hett_uav.citynav.geo import Pose, wrap_pi
from hett_uav.citynav.tasks import Benchmark, NavAgent, Task, select
from hett_uav.errors import HettError
from hett_uav.io import config_from_dict
from hett_uav.policy.evaluate import better_validation, evaluate
from hett_uav.policy.text import Vocabulary


class TrainError(HettError):
    """A training request that cannot run (bad config, missing data, unusable checkpoint to resume)."""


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


# ---------------------------------------------------------------------------------------------------
# the loop's settings, its buffer rows, their checkpoint form


@dataclass
class LoopConfig:
    """The settings of the shared DAgger loop; each trainer's config extends it (saved in checkpoints)."""

    data: str | None = None  # data root; None = the built-in synthetic city
    out: str = "runs/hett"
    refined: bool = True  # train (and validate) on processed_citynav/ (HETT's refined annotations)
    iterations: int = 6
    episodes_per_iter: int = 128
    steps_per_iter: int = 150
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    goal_warmup_steps: int = 0  # goal steps on translated problems before the first iteration
    goal_warmup_batch: int = 32
    ema_decay: float = 0.0  # exponential moving average of the weights over the steps (0 = off)
    val_split: str = "val_unseen"
    val_episodes: int = 64  # 0 = the whole split
    eval_batch: int = 16  # episodes flown together (student rollouts and validation)
    device: str = "auto"  # auto, cpu, cuda, cuda:N
    threads: int = 0  # torch CPU threads; 0 = torch's default
    resume: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("iterations", "episodes_per_iter", "batch_size", "eval_batch", "goal_warmup_batch"):
            if getattr(self, name) < 1:
                raise TrainError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("steps_per_iter", "val_episodes", "goal_warmup_steps"):
            if getattr(self, name) < 0:
                raise TrainError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise TrainError(f"lr must be a positive number, got {self.lr}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise TrainError(f"ema_decay must be in [0, 1), got {self.ema_decay}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> LoopConfig:
        return config_from_dict(cls, d, TrainError, "training config")


@dataclass
class Rollout:
    """The states one rollout visited (the poses each decision was taken at), the teacher's action labels
    where the model learns actions, and the model's cached inputs for them (`DaggerTrainer.features`)."""

    task: int
    poses: np.ndarray  # (T, 4) x, y, z, yaw_rad
    kind: str  # "teacher" or "student" (or a caller's label)
    feats: Any = None  # per-state cached inputs (tensor or array, T first); recomputed after a resume
    heatmaps: Any = None  # a second per-state cache (HETT: (T, G*G) view path logits, view path on and frozen)
    actions: np.ndarray | None = None  # (T,) the teacher's action at each state (action baselines)
    prev_actions: np.ndarray | None = None  # (T,) the action taken before each state


def buffer_to_tensors(buffer: Sequence[Rollout]) -> dict[str, torch.Tensor]:
    """The buffer as checkpoint extra tensors: index (task, length, student), poses, and the action
    columns when every rollout has them (features are not saved: they are recomputed from the poses)."""
    if not buffer:
        return {}
    index = torch.tensor([[r.task, len(r.poses), r.kind == "student"] for r in buffer], dtype=torch.int64)
    out = {"buffer/index": index, "buffer/poses": torch.from_numpy(np.concatenate([r.poses for r in buffer]))}
    if all(r.actions is not None and r.prev_actions is not None for r in buffer):
        out["buffer/actions"] = torch.from_numpy(np.concatenate([r.actions for r in buffer]).astype(np.int64))
        out["buffer/prev_actions"] = torch.from_numpy(
            np.concatenate([r.prev_actions for r in buffer]).astype(np.int64))
    return out


def buffer_from_tensors(tensors: dict[str, torch.Tensor]) -> list[Rollout]:
    if "buffer/index" not in tensors:
        return []
    poses = tensors["buffer/poses"].numpy()
    acts = tensors["buffer/actions"].numpy() if "buffer/actions" in tensors else None
    prev = tensors["buffer/prev_actions"].numpy() if "buffer/prev_actions" in tensors else None
    out, at = [], 0
    for task, n, student in tensors["buffer/index"].tolist():
        r = Rollout(int(task), poses[at: at + n].copy(), "student" if student else "teacher")
        if acts is not None and prev is not None:
            r.actions, r.prev_actions = acts[at: at + n].copy(), prev[at: at + n].copy()
        out.append(r)
        at += n
    return out


def optimizer_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict]]:
    """An optimizer's state as plain tensors and JSON param groups (no pickle)."""
    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"optim/{pid}/{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, groups


def optimizer_from_tensors(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: list[dict]) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        if key.startswith("optim/"):
            _, pid, k = key.split("/", 2)
            state.setdefault(int(pid), {})[k] = v
    pg = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in groups]
    opt.load_state_dict({"state": state, "param_groups": pg})


# ---------------------------------------------------------------------------------------------------
# distributed


def init_distributed(device: str = "auto") -> tuple[int, int, torch.device]:
    """(rank, world_size, device). Under torchrun (WORLD_SIZE > 1) joins the process group: nccl when
    the device is CUDA, gloo otherwise."""
    import torch.distributed as dist

    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise TrainError(f"device {device!r} requested but CUDA is not available")
        dev = torch.device("cuda", local_rank if world_size > 1 else (dev.index or 0))
        torch.cuda.set_device(dev)
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    return rank, (dist.get_world_size() if dist.is_initialized() else 1), dev


def _bar(it, show: bool, desc: str):
    if not show:
        return it
    from tqdm import tqdm

    return tqdm(it, desc=desc, unit="step", leave=False)


# ---------------------------------------------------------------------------------------------------
# the loop


class DaggerTrainer:
    """One DAgger run of one model. `fit()` does everything; the pieces are public for tests and benches.

    A subclass supplies `kind`, `build_model`, `teacher_rollout`, `student_agent`, `student_rollout`,
    `prepare_features` and `batch_loss` (and, where the model has them, `warmup_loss`, `validation_agent`,
    `score_validation` and the checkpoint hooks). Losses run through `self.net` (the DDP wrapper when
    there is one)."""

    kind = ""
    student_from_iteration = 0  # the first iteration with student rollouts (before it: teacher forcing)

    def __init__(self, config: LoopConfig, bench: Benchmark | None = None, train_tasks: list[Task] | None = None,
                 val_tasks: list[Task] | None = None, rank: int = 0, world_size: int = 1,
                 device: torch.device | str = "cpu"):
        self.cfg = config
        self.rank, self.world_size = rank, world_size
        self.device = torch.device(device)
        if config.threads > 0:
            torch.set_num_threads(config.threads)
        if bench is None:
            from hett_uav.citynav.cache import ensure_data

            bench = Benchmark(ensure_data(config.data), refined=config.refined)
        self.bench = bench
        self.train_tasks = train_tasks if train_tasks is not None else bench.tasks("train_seen")
        if not self.train_tasks:
            raise TrainError("no training episodes")
        if val_tasks is None:
            val_tasks = select(bench.tasks(config.val_split), config.val_episodes or None, seed=config.seed)
        self.val_tasks = val_tasks
        self.out = Path(config.out)
        self.buffer: list[Rollout] = []
        self._teacher_cache: dict[int, Rollout] = {}
        self.history: list[dict] = []
        self.best = BestKeeper()
        self.start_iteration = 0
        self.ema = WeightAverage(config.ema_decay)
        self._build()

    # -- what each model supplies --------------------------------------------------------------------------

    def build_model(self, vocab: Vocabulary) -> nn.Module:
        """A fresh network (torch is seeded with the run's seed just before)."""
        raise NotImplementedError

    def prepare_model(self) -> None:
        """After the network is on its device, before the optimizer sees its parameters (e.g. freezing)."""

    def teacher_rollout(self, ti: int) -> Rollout:
        """The demonstration's rollout of training task ti (deterministic: cached per task)."""
        raise NotImplementedError

    def student_agent(self) -> contextlib.AbstractContextManager[NavAgent]:
        """The agent that flies the current network for student rollouts (a context: it may hook the net)."""
        raise NotImplementedError

    def student_rollout(self, ti: int, flight: Flight, agent: NavAgent, k: int) -> Rollout | None:
        """The rollout of training task ti from its flight (the k-th flown), or None when it decided nothing."""
        raise NotImplementedError

    def prepare_features(self, task: Task, rollout: Rollout) -> None:
        """Fill in the model's cached inputs for every state of a rollout (`feats`, ...)."""
        raise NotImplementedError

    def has_features(self, rollout: Rollout) -> bool:
        """Whether a rollout's cached inputs are all there (default: `feats` is set)."""
        return rollout.feats is not None

    def batch_loss(self, rows: Sequence[Rollout], rng: np.random.Generator) -> torch.Tensor:
        """The training loss on buffer rows (through `self.net`)."""
        raise NotImplementedError

    def warmup_loss(self, rng: np.random.Generator) -> torch.Tensor:
        """One goal warm-up step's loss, for models that have a goal warm-up."""
        raise TrainError(f"{self.kind} has no goal warm-up (goal_warmup_steps must be 0)")

    def validation_agent(self) -> NavAgent:
        raise NotImplementedError

    def score_validation(self, report: dict) -> dict:
        """A validation row from the evaluation report (default: the summary over all episodes)."""
        return report["summary"]["all"]

    def on_best(self, val: dict) -> None:
        """A validation became the best so far (before `best` is written)."""

    def saved_policy_config(self):
        """The policy config saved with the network (HETT's control rule; None for the baselines)."""
        return None

    def checkpoint_meta(self) -> dict:
        """The model's own state for the checkpoint meta (restored by `restore`)."""
        return {}

    def restore(self, meta: dict) -> None:
        """Resume the model's own state from `last`'s meta."""

    def result(self) -> dict:
        """What `fit` returns beyond the best SR, the history and the best checkpoint's path."""
        return {}

    def train_mode(self, on: bool = True) -> None:
        """The mode the network is left in between rollouts, validation and steps (a model with frozen
        parts keeps them in eval mode, so what encodes views later still uses their calibrated statistics)."""
        self.model.train(on)

    # -- setup -------------------------------------------------------------------------------------------------

    @property
    def net(self) -> nn.Module:
        return self.ddp if self.ddp is not None else self.model

    def _build(self) -> None:
        from hett_uav.policy.checkpoint import CheckpointError, load_checkpoint

        cfg = self.cfg
        resume_ck = None
        last = self.out / "last.safetensors"
        if cfg.resume and not last.exists():
            raise TrainError(f"resume requested but {last} does not exist")
        if cfg.resume:
            try:
                resume_ck = load_checkpoint(last, kind=self.kind)
            except CheckpointError as e:
                raise TrainError(f"cannot resume from {last}: {e}") from e
            self.model = resume_ck.model
        else:
            torch.manual_seed(cfg.seed)
            self.model = self.build_model(Vocabulary.build(t.instruction for t in self.train_tasks))
        self.model.to(self.device)
        self.prepare_model()
        # what the optimizer steps and `_step` clips: fixed here, as only `prepare_model` sets requires_grad
        self._trained_params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(self._trained_params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.ddp = None
        if resume_ck is not None:
            meta = resume_ck.meta
            optimizer_from_tensors(self.opt, resume_ck.extra_tensors, meta["optimizer_groups"])
            self.start_iteration = int(meta["iteration"]) + 1
            best_ne = meta.get("best_ne_m")  # None before any validation (JSON has no inf)
            self.best = BestKeeper(float(meta["best_sr"]), math.inf if best_ne is None else float(best_ne))
            self.history = list(meta["history"])
            self.ema.load(resume_ck.extra_tensors, self.device)
            self.buffer = buffer_from_tensors(resume_ck.extra_tensors)[self.rank::self.world_size]
            self.restore(meta)
        if self.world_size > 1:
            import torch.distributed as dist
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            try:  # newer torch: buffers synced at init only
                self.ddp = DDP(self.model, device_ids=ids, forward_sync_buffers=False)
            except TypeError:
                self.ddp = DDP(self.model, device_ids=ids, broadcast_buffers=False)
            for t in self.model.state_dict().values():  # frozen weights too: every rank starts from rank 0's
                dist.broadcast(t, 0)

    # -- rollouts ----------------------------------------------------------------------------------------------

    def ensure_features(self, rollouts: Sequence[Rollout], task_list: Sequence[Task] | None = None) -> None:
        """Fill in the cached inputs of rollouts that have none (new ones, or restored by a resume)."""
        task_list = self.train_tasks if task_list is None else task_list
        for r in rollouts:
            if not self.has_features(r):
                self.prepare_features(task_list[r.task], r)

    def teacher_rollouts(self, task_ids: Sequence[int]) -> list[Rollout]:
        for ti in task_ids:
            if ti not in self._teacher_cache:
                r = self.teacher_rollout(ti)
                self.ensure_features([r])
                self._teacher_cache[ti] = r
        return [self._teacher_cache[ti] for ti in task_ids]

    def student_rollouts(self, task_ids: Sequence[int], batch: int | None = None) -> list[Rollout]:
        """Fly the current network (the moving average when on) on the training tasks; one rollout per
        task that took at least one decision, its features prepared."""
        tasks = [self.train_tasks[ti] for ti in task_ids]
        was_training = self.model.training
        try:
            with self.student_agent() as agent, self.ema.applied(self.model):
                flights = fly_students(agent, self.bench, tasks, batch or self.cfg.eval_batch)
        finally:
            self.train_mode(was_training)
        out = []
        for k, (ti, f) in enumerate(zip(task_ids, flights, strict=True)):
            r = self.student_rollout(ti, f, agent, k)
            if r is not None:
                out.append(r)
        self.ensure_features(out)
        return out

    # -- steps -------------------------------------------------------------------------------------------------

    def _step(self, loss: torch.Tensor, synced: bool) -> None:
        """One optimizer step on `loss`; `synced`: its gradients were averaged over ranks by DDP's forward
        (otherwise they are averaged here)."""
        params = self._trained_params
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if not synced and self.ddp is not None:
            import torch.distributed as dist

            for p in params:
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                dist.all_reduce(p.grad)
                p.grad /= self.world_size
        if self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        self.opt.step()

    def train_steps(self, n_steps: int, rng: np.random.Generator, bar: bool = False) -> list[float]:
        """n_steps optimizer steps on batches drawn from this rank's buffer; the per-step losses."""
        if not self.buffer:
            raise TrainError("the training buffer is empty")
        self.ensure_features(self.buffer)
        self.train_mode(True)
        losses = []
        for _ in _bar(range(n_steps), bar, f"train {self.kind}"):
            idx = draw_batch(len(self.buffer), self.cfg.batch_size, rng)
            loss = self.batch_loss([self.buffer[i] for i in idx], rng)
            self._step(loss, synced=True)
            self.ema.update(self.model)
            losses.append(loss.item())
        return losses

    def goal_warmup(self, n_steps: int, rng: np.random.Generator, bar: bool = False) -> list[float]:
        """n_steps of the model's goal warm-up (`warmup_loss`), before DAgger; the per-step losses."""
        self.train_mode(True)
        losses = []
        for _ in _bar(range(n_steps), bar, f"{self.kind} goal warm-up"):
            loss = self.warmup_loss(rng)
            self._step(loss, synced=False)
            losses.append(loss.item())
        return losses

    # -- validation, checkpoints ------------------------------------------------------------------------------

    def validate(self) -> dict:
        """The validation row of the current network (the moving average when on)."""
        agent = self.validation_agent()
        with self.ema.applied(self.model):
            report = evaluate(agent, self.bench, self.val_tasks, self.cfg.val_split, self.cfg.eval_batch,
                              progress=self.cfg.progress and self.rank == 0, rank=self.rank,
                              world_size=self.world_size)
        self.train_mode(True)
        return self.score_validation(report)

    def _gather_buffer(self) -> list[Rollout]:
        if self.world_size == 1:
            return list(self.buffer)
        import torch.distributed as dist

        mine = [(r.task, r.poses, r.kind, r.actions, r.prev_actions) for r in self.buffer]
        shards: list[Any] = [None] * self.world_size
        dist.all_gather_object(shards, mine)
        return [Rollout(t, p, k, actions=a, prev_actions=pa) for shard in shards for (t, p, k, a, pa) in shard]

    def save(self, name: str, iteration: int, with_state: bool) -> Path | None:
        """Write `out/name.safetensors` (rank 0 only); with_state adds optimizer and buffer for resuming."""
        from hett_uav.policy.checkpoint import save_checkpoint

        everything = self._gather_buffer() if with_state else []
        if self.rank != 0:
            return None
        extra, groups = optimizer_to_tensors(self.opt) if with_state else ({}, [])
        if with_state:
            extra.update(buffer_to_tensors(everything))
            extra.update(self.ema.state())
        meta = {"train_config": self.cfg.to_dict(), "iteration": iteration, "best_sr": self.best.sr_pct,
                "best_ne_m": self.best.ne_m if math.isfinite(self.best.ne_m) else None,
                **self.checkpoint_meta(), "history": self.history, "optimizer_groups": groups,
                "world_size": self.world_size}
        path, pcfg = self.out / f"{name}.safetensors", self.saved_policy_config()
        if with_state:  # the raw weights, to continue training; the average rides along in `extra`
            return save_checkpoint(path, self.model, pcfg, meta, extra)
        with self.ema.applied(self.model):
            return save_checkpoint(path, self.model, pcfg, meta, extra)

    # -- the loop ------------------------------------------------------------------------------------------------

    def iteration_tasks(self, iteration: int) -> list[int]:
        """This rank's share of the episodes drawn for an iteration (the draw is the same on every rank)."""
        rng = np.random.default_rng([self.cfg.seed, iteration])
        n = len(self.train_tasks)
        order = rng.permutation(n)
        k = min(self.cfg.episodes_per_iter, n)
        chosen = sorted(order[:k].tolist(), key=lambda i: (self.train_tasks[i].map_name, i))
        return chosen[self.rank::self.world_size]

    def run_iteration(self, iteration: int) -> dict:
        t0 = time.perf_counter()
        torch.manual_seed(self.cfg.seed * 1000 + iteration)
        rng = np.random.default_rng([self.cfg.seed, iteration, self.rank])
        bar = self.cfg.progress and self.rank == 0
        warm = []
        if iteration == 0 and self.cfg.goal_warmup_steps:
            warm = self.goal_warmup(self.cfg.goal_warmup_steps, rng, bar=bar)
        ids = self.iteration_tasks(iteration)
        teacher = self.teacher_rollouts(ids)
        student = self.student_rollouts(ids) if iteration >= self.student_from_iteration else []
        self.buffer.extend(teacher)
        self.buffer.extend(student)
        t1 = time.perf_counter()
        losses = self.train_steps(self.cfg.steps_per_iter, rng, bar=bar)
        t2 = time.perf_counter()
        val = self.validate()
        t3 = time.perf_counter()
        n_states = sum(len(r.poses) for r in teacher + student)
        row = {"iteration": iteration, "episodes": len(ids) * self.world_size, "states": n_states,
               "goal_warmup": {"steps": len(warm), "loss_first": warm[0], "loss_last": float(np.mean(warm[-20:]))}
               if warm else None,
               "buffer_rollouts": len(self.buffer), "loss_first": losses[0] if losses else None,
               "loss_last": float(np.mean(losses[-10:])) if losses else None, "val": val,
               "seconds": {"rollouts": t1 - t0, "train": t2 - t1, "validate": t3 - t2},
               "train_samples_per_s": (len(losses) * self.cfg.batch_size) / (t2 - t1) if losses else 0.0}
        self.history.append(row)
        if self.best.offer(val["sr_pct"], val["ne_m"]):
            self.on_best(val)
            self.save("best", iteration, with_state=False)
        self.save("last", iteration, with_state=True)
        if self.rank == 0:
            from hett_uav.io import write_json

            write_json(self.out / "train_log.json", {"config": self.cfg.to_dict(), "history": self.history}, indent=1)
        return row

    def fit(self, log=print) -> dict:
        """Run the remaining iterations; returns {"best_sr_pct", "history", "best", ...`result()`}."""
        for it in range(self.start_iteration, self.cfg.iterations):
            row = self.run_iteration(it)
            if self.rank == 0 and log is not None:
                v, w = row["val"], row["goal_warmup"]
                if w:
                    log(f"{self.kind} goal warm-up: loss {w['loss_first']:.4f} -> {w['loss_last']:.4f}")
                loss = ("no steps" if row["loss_first"] is None
                        else f"loss {row['loss_first']:.4f} -> {row['loss_last']:.4f}")
                stop = f" (stop > {v['stop_threshold']:.2f})" if "stop_threshold" in v else ""
                log(f"{self.kind} iter {it}: {loss}, {self.cfg.val_split} SR {v['sr_pct']:.1f}% "
                    f"NE {v['ne_m']:.1f} m{stop}, {sum(row['seconds'].values()):.0f} s")
        return {"best_sr_pct": self.best.sr_pct, "history": self.history, "best": str(self.out / "best.safetensors"),
                **self.result()}


def run_training(trainer: type[DaggerTrainer], config: LoopConfig, log=print) -> dict:
    """Entry point: set up (DDP when launched by torchrun), train, clean up."""
    import torch.distributed as dist

    rank, world_size, device = init_distributed(config.device)
    try:
        result = trainer(config, rank=rank, world_size=world_size, device=device).fit(log=log if rank == 0 else None)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return result


def load_config_file(path: str | Path) -> dict:
    """A JSON or YAML file of training config fields."""
    path = Path(path)
    if not path.is_file():
        raise TrainError(f"config file {path} does not exist")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:  # yaml and json raise different types
        raise TrainError(f"{path}: not a readable config: {e}") from e
    if not isinstance(data, dict):
        raise TrainError(f"{path}: a config file holds a mapping of training config fields")
    return data
