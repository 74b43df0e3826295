"""DAgger training of the HETT network, single process or DDP under torchrun.

Per iteration, for a fresh draw of training episodes:
  1. teacher-forced rollout: the states of the demonstration (the reference path sampled every
     `teacher_spacing_m`, at most `max_states` of them, facing the direction of travel);
  2. student rollout: the current network flies the episode as `HettAgent` through `dagger.fly_students`
     (`citynav.env.fly_batch`, the flight logic of the evaluator and `CityNavEnv`; `PolicyBatch`, the control
     rule the evaluator and the onboard agent use);
  3. the teacher relabels every visited state of both (`citynav.teacher.hett_labels`: the goal
     normalised in the 410 m frame, the relative heading as (sin, cos), progress = clip(1 - d / 100 m,
     0, 1)), the rollouts join the aggregated buffer, and the network takes `steps_per_iter` AdamW
     steps on episode prefixes drawn from it (loss 2.0 goal + 1.5 heading + 0.1 progress);
  4. validation on `val_split` with the stop threshold tuned from one run (`evaluate.tune_stop_threshold`);
     the best validation SR is kept as `best.safetensors` with that threshold in its policy config.
The parts HETT and the baselines share (rollout collection, batch draws, the weights' moving average,
model selection, checkpoint files) are in `dagger.py`.
With `ema_decay` the student rollouts, the validation and `best` use a moving average of the weights
over the DAgger steps; with `goal_aux_batch` every DAgger step also keeps the warm-up's goal loss.

Speed on CPUs: with `freeze_visual` (the default) the Darknet encoder keeps its initial (or loaded
Darknet) weights, its batch-norm statistics calibrated once on training views, so each visited state is
encoded once (teacher states once per episode, student states by a hook during the rollout itself) and
training only runs the rest of the network on the cached 7 x 7 feature maps, which it hands to the model
as `HettBatch.view_features`. `freeze_visual=False` trains
end to end, re-rendering every view (for GPUs).

`view_path_init` (a `scripts/probe_fine_heading.py --encoder viewpath --save` file) turns on HETT's view path
token (`HettConfig.view_path`) with those weights; with `freeze_visual` it is frozen too and its heatmap
logits are cached per visited state like the Darknet features (`HettBatch.view_heatmap`).

`last.safetensors` (checkpoint.py: tensors + JSON sidecar, no pickle) also holds the optimizer state and
the buffer's visited poses, so `resume=True` continues from the last finished iteration. Randomness is
seeded per (seed, iteration, rank), so a resumed run draws what the uninterrupted one would have.

DDP: launched by torchrun (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`), gloo on CPU and nccl on GPU; ranks
roll out disjoint shards of each iteration's episodes, gradients are all-reduced by
DistributedDataParallel, and validation shards episodes across ranks and gathers the results.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hett_uav.citynav.geo import Pose, wrap_pi
from hett_uav.citynav.tasks import Benchmark, Task, select
from hett_uav.citynav.teacher import hett_labels
from hett_uav.errors import HettError
from hett_uav.policy.dagger import (
    BestKeeper,
    WeightAverage,
    draw_batch,
    fly_students,
    shifted_goal_sample,
    teacher_forced_poses,
)
from hett_uav.policy.darknet import calibrate_batch_norm
from hett_uav.policy.evaluate import DEFAULT_THRESHOLDS, HettAgent, evaluate, tune_stop_threshold
from hett_uav.policy.model import HettBatch, HettConfig, HettModel, HettTargets, preprocess_view
from hett_uav.policy.policy import PolicyBatch, PolicyConfig
from hett_uav.policy.text import Vocabulary


class TrainError(HettError):
    """A training request that cannot run (bad config, missing data, unusable checkpoint to resume)."""


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved in every checkpoint's meta."""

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
    freeze_visual: bool = True
    darknet_weights: str = ""
    visual_init: str = ""  # a `hett-uav pretrain-visual` result loaded into the Darknet before freezing it
    view_path_init: str = ""  # a trained view path (`viewpath.save_viewpath`): HETT's fine stage reads its heatmap
    teacher_spacing_m: float = 50.0
    goal_warmup_steps: int = 0  # coarse-stage goal steps with translation augmentation before DAgger
    goal_warmup_batch: int = 32
    goal_aux_batch: int = 0  # translated goal problems added to every DAgger step's loss (0 = none)
    ema_decay: float = 0.0  # exponential moving average of the weights over DAgger steps (0 = off)
    max_states: int = 20
    val_split: str = "val_unseen"
    val_episodes: int = 64  # 0 = the whole split
    eval_batch: int = 16
    device: str = "auto"  # auto, cpu, cuda, cuda:N
    threads: int = 0  # torch CPU threads; 0 = torch's default
    resume: bool = False
    progress: bool = True
    model: dict = field(default_factory=dict)  # HettConfig overrides
    policy: dict = field(default_factory=dict)  # PolicyConfig overrides

    def __post_init__(self) -> None:
        for name in ("iterations", "episodes_per_iter", "batch_size", "max_states", "eval_batch"):
            if getattr(self, name) < 1:
                raise TrainError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.steps_per_iter < 0 or self.val_episodes < 0 or self.goal_warmup_steps < 0 or self.goal_aux_batch < 0:
            raise TrainError("steps_per_iter, val_episodes, goal_warmup_steps and goal_aux_batch must be >= 0")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise TrainError(f"lr must be a positive number, got {self.lr}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise TrainError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.teacher_spacing_m <= 0:
            raise TrainError(f"teacher_spacing_m must be positive, got {self.teacher_spacing_m}")
        for what, cls, overrides in (("model", HettConfig, self.model), ("policy", PolicyConfig, self.policy)):
            if not isinstance(overrides, dict):
                raise TrainError(f"{what} overrides must be a mapping of {cls.__name__} fields")
            unknown = sorted(set(overrides) - {f.name for f in fields(cls)})
            if unknown:
                raise TrainError(f"unknown {what} config fields {unknown} (see {cls.__name__})")
            cls(**overrides)  # range checks raise their own HettError

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise TrainError(f"unknown training config fields {unknown}")
        return cls(**d)


# ---------------------------------------------------------------------------------------------------
# the teacher


def teacher_labels(task: Task, poses: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The labels of visited poses: goal (T, 2) unit (u, v) in [0, 1], heading (T, 2) = (sin, cos) of
    the turn to the target, progress (T,) = clip(1 - dist_xy / 100 m, 0, 1)."""
    frame = task.frame
    goal = np.zeros((len(poses), 2), np.float32)
    heading = np.zeros((len(poses), 2), np.float32)
    prog = np.zeros(len(poses), np.float32)
    for k, p in enumerate(poses):
        lab = hett_labels(tuple(float(v) for v in p[:4]), task.target_xy, frame)
        goal[k] = (min(max(lab.goal_u, 0.0), 1.0), min(max(lab.goal_v, 0.0), 1.0))
        heading[k] = (lab.heading_sin, lab.heading_cos)
        prog[k] = lab.progress
    return goal, heading, prog


def near_target_walk(task: Task, rng: np.random.Generator, n_states: int = 8, spread_m: float = 30.0,
                     step_m: float = 5.0, p_face: float = 0.5) -> list[Pose]:
    """States like the fine stage's, for probing it: a start |N(0, spread_m)| (at most 2.5 spread_m) from
    the target in a random direction with a random yaw, at the episode's altitude; before each next state
    the walker turns to face the target with probability p_face, else by a N(0, 1 rad) turn, then moves
    step_m ahead. spread_m = 30 m is about the coarse stage's median goal error on unseen maps."""
    tx, ty = task.target_xy
    r = min(abs(float(rng.normal(0.0, spread_m))), 2.5 * spread_m)
    a = float(rng.uniform(-math.pi, math.pi))
    x, y, z = tx + r * math.cos(a), ty + r * math.sin(a), float(task.start[2])
    yaw = float(rng.uniform(-math.pi, math.pi))
    poses: list[Pose] = []
    for _ in range(n_states):
        poses.append((x, y, z, yaw))
        if rng.random() < p_face:
            yaw = math.atan2(ty - y, tx - x)
        else:
            yaw = wrap_pi(yaw + float(rng.normal(0.0, 1.0)))
        x, y = x + step_m * math.cos(yaw), y + step_m * math.sin(yaw)
    return poses


@dataclass
class Rollout:
    """The states one rollout visited (the poses each decision was taken at) and their cached features."""

    task: int
    poses: np.ndarray  # (T, 4) x, y, z, yaw_rad
    kind: str  # "teacher" or "student"
    feats: torch.Tensor | None = None  # (T, C, 7, 7) float16 when the visual encoder is frozen
    heatmaps: torch.Tensor | None = None  # (T, G*G) float16 view path logits (view path on and frozen)


class _FeatureRecorder:
    """A `HettAgent` whose network calls are recorded: per episode, the Darknet feature map of every view
    the network encoded (`captured` is filled by a forward hook on the encoder, one tensor per act())."""

    def __init__(self, agent: HettAgent, max_steps: int, record: bool = True, record_heatmaps: bool = False):
        self.agent, self.max_steps, self.record = agent, max_steps, record
        self.record_heatmaps = record_heatmaps
        self.name, self.needs_observation, self.max_calls = agent.name, agent.needs_observation, agent.max_calls
        self.captured: list[torch.Tensor] = []
        self.captured_heatmaps: list[torch.Tensor] = []  # the view path's logits, by a hook like `captured`
        self.feats: list[list[torch.Tensor]] = []
        self.heatmaps: list[list[torch.Tensor]] = []

    def reset(self, tasks: Sequence[Task]) -> None:
        self.agent.reset(tasks)
        self._base = len(self.feats)
        self.feats.extend([] for _ in tasks)
        self.heatmaps.extend([] for _ in tasks)
        self._calls = [0] * len(tasks)

    def act(self, observations, poses):
        ran = [i for i, o in enumerate(observations) if o is not None and self._calls[i] < self.max_steps]
        for i, o in enumerate(observations):
            self._calls[i] += o is not None
        self.captured.clear()
        self.captured_heatmaps.clear()
        steps = self.agent.act(observations, poses)
        for on, captured, store in ((self.record, self.captured, self.feats),
                                    (self.record_heatmaps, self.captured_heatmaps, self.heatmaps)):
            if ran and on:
                f = captured[0].clone().to(torch.float16).cpu()
                if f.shape[0] != len(ran):
                    raise TrainError(f"feature hook saw {f.shape[0]} views for {len(ran)} episodes")
                for k, i in enumerate(ran):
                    store[self._base + i].append(f[k])
        return steps


# ---------------------------------------------------------------------------------------------------
# distributed helpers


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


# ---------------------------------------------------------------------------------------------------
# optimizer state and buffer as plain tensors (no pickle)


def optimizer_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict]]:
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


def buffer_to_tensors(buffer: Sequence[Rollout]) -> dict[str, torch.Tensor]:
    if not buffer:
        return {}
    index = torch.tensor([[r.task, len(r.poses), r.kind == "student"] for r in buffer], dtype=torch.int64)
    return {"buffer/index": index, "buffer/poses": torch.from_numpy(np.concatenate([r.poses for r in buffer]))}


def buffer_from_tensors(tensors: dict[str, torch.Tensor]) -> list[Rollout]:
    if "buffer/index" not in tensors:
        return []
    poses = tensors["buffer/poses"].numpy()
    out, at = [], 0
    for task, n, student in tensors["buffer/index"].tolist():
        out.append(Rollout(int(task), poses[at: at + n].copy(), "student" if student else "teacher"))
        at += n
    return out


# ---------------------------------------------------------------------------------------------------
# the trainer


class Trainer:
    """One DAgger run. `fit()` does everything; the pieces are public for tests and benches."""

    def __init__(self, config: TrainConfig, bench: Benchmark | None = None, train_tasks: list[Task] | None = None,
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
        self._landmark_cache: dict[int, torch.Tensor] = {}
        self.history: list[dict] = []
        self.best = BestKeeper()
        self.start_iteration = 0
        self.stop_threshold = PolicyConfig(**config.policy).stop_threshold
        self.ema = WeightAverage(config.ema_decay)
        self._build()

    # -- setup ------------------------------------------------------------------------------------------

    def _build(self) -> None:
        cfg = self.cfg
        resume_ck = None
        last = self.out / "last.safetensors"
        if cfg.resume and last.exists():
            from hett_uav.policy.checkpoint import CheckpointError, load_checkpoint

            try:
                resume_ck = load_checkpoint(last)
            except CheckpointError as e:
                raise TrainError(f"cannot resume from {last}: {e}") from e
            self.model = resume_ck.model
        elif cfg.resume and not last.exists():
            raise TrainError(f"resume requested but {last} does not exist")
        else:
            torch.manual_seed(cfg.seed)
            vocab = Vocabulary.build(t.instruction for t in self.train_tasks)
            vp_init = self._load_view_path(vocab) if cfg.view_path_init else None
            model_cfg = dict(cfg.model)
            if vp_init is not None:
                model_cfg.update(view_path=True, view_path_config=vp_init.config.to_dict())
            self.model = HettModel(HettConfig(**model_cfg), vocab)
            if vp_init is not None:
                self.model.viewpath.load_state_dict(vp_init.state_dict())
            if cfg.darknet_weights:
                from hett_uav.policy.darknet import load_darknet_weights

                load_darknet_weights(self.model.darknet, cfg.darknet_weights)
            if cfg.visual_init:
                from hett_uav.policy.pretrain import PretrainError, load_visual_init

                try:
                    load_visual_init(self.model.darknet, cfg.visual_init)
                except PretrainError as e:
                    raise TrainError(str(e)) from e
        self.model.to(self.device)
        self.policy_config = PolicyConfig(**{**cfg.policy})
        self.darknet = self.model.darknet
        self.cache_heatmaps = cfg.freeze_visual and self.model.viewpath is not None
        if cfg.freeze_visual:
            self.darknet.requires_grad_(False)
            self.darknet.eval()
            if self.model.viewpath is not None:
                self.model.viewpath.requires_grad_(False)
                self.model.viewpath.eval()
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.ddp = None
        if resume_ck is not None:
            meta = resume_ck.meta
            optimizer_from_tensors(self.opt, resume_ck.extra_tensors, meta["optimizer_groups"])
            self.start_iteration = int(meta["iteration"]) + 1
            best_ne = meta.get("best_ne_m")  # None before any validation (JSON has no inf)
            self.best = BestKeeper(float(meta["best_sr"]), math.inf if best_ne is None else float(best_ne))
            self.history = list(meta["history"])
            self.stop_threshold = float(meta["stop_threshold"])
            self.ema.load(resume_ck.extra_tensors, self.device)
            everything = buffer_from_tensors(resume_ck.extra_tensors)
            self.buffer = everything[self.rank::self.world_size]
            self._calibrated = True
        else:
            self._calibrated = bool(cfg.darknet_weights or cfg.visual_init) or not cfg.freeze_visual
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            try:  # newer torch: buffers synced at init only
                self.ddp = DDP(self.model, device_ids=ids, forward_sync_buffers=False)
            except TypeError:
                self.ddp = DDP(self.model, device_ids=ids, broadcast_buffers=False)
            self._broadcast_darknet()

    def _load_view_path(self, vocab: Vocabulary):
        """The `view_path_init` view path; its vocabulary must be HETT's (both built from train_seen)."""
        from hett_uav.policy.viewpath import ViewPathError, load_viewpath

        try:
            net = load_viewpath(self.cfg.view_path_init)
        except ViewPathError as e:
            raise TrainError(str(e)) from e
        if net.text.vocab.words != vocab.words:
            raise TrainError(f"view path {self.cfg.view_path_init} was trained with another vocabulary than "
                             f"these training instructions' ({len(net.text.vocab)} vs {len(vocab)} words)")
        if self.cfg.model.get("view_path") is False:
            raise TrainError("view_path_init given but the model overrides say view_path false")
        return net

    def _broadcast_darknet(self) -> None:
        import torch.distributed as dist

        for t in self.darknet.state_dict().values():
            dist.broadcast(t, 0)

    def _calibrate(self, views: torch.Tensor) -> None:
        """Batch-norm statistics of the frozen random Darknet from training views (cumulative average)."""
        calibrate_batch_norm(self.darknet, views, self.device)
        self._calibrated = True

    # -- observations -------------------------------------------------------------------------------------

    def render_views(self, task: Task, poses: Sequence[Sequence[float]]) -> torch.Tensor:
        """(T, 4, 224, 224) preprocessed RGB-D views of poses (float32, on CPU)."""
        rend = self.bench.renderer(task.map_name)
        obs = [rend.render(*p[:4]) for p in poses]
        rgb = torch.from_numpy(np.stack([o.rgb for o in obs]))
        depth = torch.from_numpy(np.stack([o.depth_m for o in obs]))
        return preprocess_view(rgb, depth)

    def _features(self, views: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            out = [self.model.encode_views(views[lo: lo + 16].to(self.device)) for lo in range(0, len(views), 16)]
        return torch.cat(out).to(torch.float16).cpu()

    def _heatmaps(self, task: Task, views: torch.Tensor, poses: np.ndarray) -> torch.Tensor:
        """(T, G*G) float16 view path logits of a rollout's preprocessed views, for the task's instruction."""
        tokens = {k: v.to(self.device) for k, v in self.model.tokenize([task.instruction]).items()}
        alt = torch.as_tensor(np.asarray(poses)[:, 2] - task.ground_level_m, dtype=torch.float32)
        out = []
        with torch.no_grad():
            for lo in range(0, len(views), 16):
                v = views[lo: lo + 16].to(self.device)
                rep = {k: t.expand(len(v), *t.shape[1:]) for k, t in tokens.items()}
                out.append(self.model.encode_heatmap(v, alt[lo: lo + 16].to(self.device), rep))
        return torch.cat(out).to(torch.float16).cpu()

    def landmark_map(self, ti: int, task_list: Sequence[Task] | None = None) -> torch.Tensor:
        """The landmark map of task ti of task_list (default: the training tasks, whose maps are cached)."""
        cached = task_list is None or task_list is self.train_tasks
        if cached and ti in self._landmark_cache:
            return self._landmark_cache[ti]
        t = (self.train_tasks if cached else task_list)[ti]
        m = torch.from_numpy(t.frame.landmark_map(t.landmarks, self.model.config.landmark_px))
        if cached:
            self._landmark_cache[ti] = m
        return m

    # -- rollouts -------------------------------------------------------------------------------------------

    def ensure_calibrated(self, task_ids: Sequence[int]) -> None:
        """Calibrate a frozen random Darknet's batch norm once, on the first teacher views of up to 32 of
        the given training tasks (a no-op for loaded or trained encoders)."""
        if not task_ids or not self.cfg.freeze_visual or self._calibrated:
            return
        views = [self.render_views(self.train_tasks[ti], teacher_forced_poses(self.train_tasks[ti],
                 self.cfg.teacher_spacing_m, self.cfg.max_states)[:4]) for ti in sorted(task_ids)[:32]]
        self._calibrate(torch.cat(views)[:128])

    def encode_rollout(self, task: Task, ti: int, poses: Sequence[Sequence[float]], kind: str) -> Rollout:
        """A Rollout of `poses` on `task` (index ti of the task list it will be batched with), with its
        Darknet features when the encoder is frozen."""
        r = Rollout(ti, np.asarray(poses, dtype=np.float64), kind)
        if self.cfg.freeze_visual:
            views = self.render_views(task, r.poses)
            r.feats = self._features(views)
            if self.cache_heatmaps:
                r.heatmaps = self._heatmaps(task, views, r.poses)
        return r

    def teacher_rollouts(self, task_ids: Sequence[int]) -> list[Rollout]:
        self.ensure_calibrated([ti for ti in task_ids if ti not in self._teacher_cache])
        for ti in task_ids:
            if ti not in self._teacher_cache:
                task = self.train_tasks[ti]
                poses = teacher_forced_poses(task, self.cfg.teacher_spacing_m, self.cfg.max_states)
                self._teacher_cache[ti] = self.encode_rollout(task, ti, poses, "teacher")
        return [self._teacher_cache[ti] for ti in task_ids]

    def student_rollouts(self, task_ids: Sequence[int], batch: int = 16) -> list[Rollout]:
        """Fly the current network (the moving average when on) on the tasks through `HettAgent` and
        `dagger.fly_students`; record the pose (and, frozen, the Darknet features, by a forward hook on
        the encoder) of every decision the network took."""
        tasks = [self.train_tasks[ti] for ti in task_ids]
        pcfg = PolicyConfig(**{**self.policy_config.to_dict(), "stop_threshold": self.stop_threshold})
        agent = _FeatureRecorder(HettAgent(PolicyBatch(self.model, pcfg, self.device)), pcfg.max_steps,
                                 record=self.cfg.freeze_visual, record_heatmaps=self.cache_heatmaps)
        was_training = self.model.training
        hooks = [self.darknet.register_forward_hook(lambda m, i, o: agent.captured.append(o))]
        if self.cache_heatmaps:
            hooks.append(self.model.viewpath.register_forward_hook(lambda m, i, o: agent.captured_heatmaps.append(o)))
        try:
            with self.ema.applied(self.model):
                flights = fly_students(agent, self.bench, tasks, batch)
        finally:
            for hook in hooks:
                hook.remove()
            self.model.train(was_training)
            if self.cfg.freeze_visual:
                self.darknet.eval()
                if self.model.viewpath is not None:
                    self.model.viewpath.eval()
        out = []
        for ti, f, feats, hms in zip(task_ids, flights, agent.feats, agent.heatmaps, strict=True):
            poses = [f.trajectory[k] for k in f.decision_at[: pcfg.max_steps]]  # the network's decisions
            if poses:
                stacked = torch.stack(feats) if self.cfg.freeze_visual and feats else None
                heat = torch.stack(hms) if self.cache_heatmaps and hms else None
                out.append(Rollout(ti, np.array(poses), "student", stacked, heat))
        return out

    def ensure_features(self, rollouts: Sequence[Rollout], task_list: Sequence[Task] | None = None) -> None:
        """Encode rollouts restored without features (after a resume)."""
        if not self.cfg.freeze_visual:
            return
        task_list = self.train_tasks if task_list is None else task_list
        for r in rollouts:
            if r.feats is None or (self.cache_heatmaps and r.heatmaps is None):
                views = self.render_views(task_list[r.task], r.poses)
                r.feats = self._features(views)
                if self.cache_heatmaps:
                    r.heatmaps = self._heatmaps(task_list[r.task], views, r.poses)

    # -- batches and steps ----------------------------------------------------------------------------------

    def make_batch(self, rollouts: Sequence[Rollout], task_list: Sequence[Task] | None = None
                   ) -> tuple[HettBatch, HettTargets]:
        """Padded (B, T) batch of whole rollouts and their teacher labels; `Rollout.task` indexes
        task_list (default: the training tasks)."""
        b = len(rollouts)
        t = max(len(r.poses) for r in rollouts)
        task_list = self.train_tasks if task_list is None else task_list
        tasks = [task_list[r.task] for r in rollouts]
        tokens = {k: v.to(self.device) for k, v in self.model.tokenize([x.instruction for x in tasks]).items()}
        lm = torch.stack([self.landmark_map(r.task, task_list) for r in rollouts]).unsqueeze(1)
        pose = torch.zeros(b, t, 5)
        mask = torch.zeros(b, t, dtype=torch.bool)
        goal, heading, prog = torch.zeros(b, t, 2), torch.zeros(b, t, 2), torch.zeros(b, t)
        views, heat = [], []
        for k, (r, task) in enumerate(zip(rollouts, tasks, strict=True)):
            n = len(r.poses)
            pose[k, :n] = torch.from_numpy(np.stack([task.frame.pose_features(*p) for p in r.poses]))
            mask[k, :n] = True
            g, h, p = teacher_labels(task, r.poses)
            goal[k, :n], heading[k, :n], prog[k, :n] = torch.from_numpy(g), torch.from_numpy(h), torch.from_numpy(p)
            v = r.feats.float() if self.cfg.freeze_visual else self.render_views(task, r.poses)
            pad = torch.zeros((t - n,) + tuple(v.shape[1:]))
            views.append(torch.cat([v, pad]))
            if self.cache_heatmaps:
                heat.append(torch.cat([r.heatmaps.float(), torch.zeros(t - n, r.heatmaps.shape[1])]))
        d = self.device
        views_t = torch.stack(views).to(d)
        if self.cfg.freeze_visual:  # cached feature maps through the model's own interface
            batch = HettBatch(tokens, lm.to(d), None, pose.to(d), mask.to(d), view_features=views_t,
                              view_heatmap=torch.stack(heat).to(d) if self.cache_heatmaps else None)
        else:
            batch = HettBatch(tokens, lm.to(d), views_t, pose.to(d), mask.to(d))
        return batch, HettTargets(goal.to(d), heading.to(d), prog.to(d))

    def loss_on(self, rollouts: Sequence[Rollout]) -> float:
        """The loss on a fixed set of rollouts, without a step (eval mode, no grad)."""
        self.ensure_features(rollouts)
        was = self.model.training
        self.model.eval()
        with torch.no_grad():
            out = self.model(*self.make_batch(rollouts))
        self.model.train(was)
        return float(out.loss)

    def heading_error_deg(self, rollouts: Sequence[Rollout], task_list: Sequence[Task] | None = None,
                          batch: int = 32) -> float:
        """Mean angle (degrees) between the heading the network predicts at every state of the rollouts and
        the teacher's (the turn to face the target); eval mode, no gradient. 90 is what a heading that
        knows nothing scores on headings spread over the circle."""
        self.ensure_features(rollouts, task_list)
        was = self.model.training
        self.model.eval()
        errs = []
        with torch.no_grad():
            for lo in range(0, len(rollouts), batch):
                b, tg = self.make_batch(rollouts[lo: lo + batch], task_list)
                out = self.model(b)
                e = torch.atan2(tg.heading[..., 0], tg.heading[..., 1]) - out.turn_rad
                errs.append(torch.atan2(torch.sin(e), torch.cos(e)).abs()[b.step_mask])
        self.model.train(was)
        return math.degrees(float(torch.cat(errs).mean()))

    def train_steps(self, n_steps: int, rng: np.random.Generator, bar: bool = False) -> list[float]:
        """n_steps AdamW steps on batches drawn from this rank's buffer; the per-step losses."""
        if not self.buffer:
            raise TrainError("the training buffer is empty")
        self.ensure_features(self.buffer)
        net = self.ddp if self.ddp is not None else self.model
        self.model.train()
        if self.cfg.freeze_visual:
            self.darknet.eval()
        losses = []
        it = range(n_steps)
        pbar = None
        if bar:
            from tqdm import tqdm

            it = pbar = tqdm(it, desc="train", unit="step", leave=False)
        params = [p for p in self.model.parameters() if p.requires_grad]
        for _ in it:
            idx = draw_batch(len(self.buffer), self.cfg.batch_size, rng)
            batch, targets = self.make_batch([self.buffer[i] for i in idx])
            out = net(batch, targets)
            loss = out.loss
            if self.cfg.goal_aux_batch:
                loss = loss + self._translated_goal_loss(rng, self.cfg.goal_aux_batch)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if self.cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
            self.opt.step()
            self.ema.update(self.model)
            losses.append(loss.item())
            if pbar is not None:
                pbar.set_postfix(loss=f"{losses[-1]:.4f}")
        return losses

    def goal_loss(self, tasks: Sequence[Task], samples) -> torch.Tensor:
        """Weighted goal MSE of the coarse stage at an episode's first step (no history) on
        (landmark polygons, goal) samples."""
        m, cfg, dev = self.model, self.model.config, self.device
        lm = np.stack([t.frame.landmark_map(p, cfg.landmark_px) for t, (p, _) in zip(tasks, samples, strict=True)])
        goal = torch.from_numpy(np.stack([g for _, g in samples])).to(dev)
        tokens = {k: v.to(dev) for k, v in m.text.tokenize([t.instruction for t in tasks]).items()}
        b, d, s2 = len(tasks), cfg.d_model, cfg.history_grid ** 2
        e, e_mask = m.encode_instruction(tokens)
        lmk = m.encode_landmarks(torch.from_numpy(lm).unsqueeze(1).to(dev))
        f = e.new_zeros(b, s2, d)
        f_mask = torch.zeros(b, s2, dtype=torch.bool, device=dev)
        out = m.decide(e, e_mask, lmk, f, f_mask, e.new_zeros(b, d), e.new_zeros(b, d))
        return cfg.goal_weight * ((out.goal - goal) ** 2).mean()

    def _translated_goal_loss(self, rng: np.random.Generator, n: int) -> torch.Tensor:
        """The goal loss on n training problems, each translated by a random offset (`shifted_goal_sample`).
        The warm-up's whole loss; in DAgger steps (`goal_aux_batch`) it keeps the landmark-to-goal mapping
        that the few rollouts a step would otherwise let the coarse stage forget (validation SR fell from
        35 % to a few % over later iterations without it)."""
        ids = rng.choice(len(self.train_tasks), size=min(n, len(self.train_tasks)), replace=False)
        tasks = [self.train_tasks[i] for i in ids]
        return self.goal_loss(tasks, [shifted_goal_sample(t, rng) for t in tasks])

    def goal_warmup(self, n_steps: int, rng: np.random.Generator, bar: bool = False) -> list[float]:
        """Supervise the coarse stage's goal alone (no history yet, as at an episode's first step) on
        translated copies of the training problems; cheap (no views), so it runs many more samples than
        DAgger can. The loss is the goal term of the training loss."""
        m = self.model
        net = self.ddp if self.ddp is not None else None
        params = [p for p in m.parameters() if p.requires_grad]
        m.train()
        losses = []
        it = range(n_steps)
        if bar:
            from tqdm import tqdm

            it = tqdm(it, desc="goal warm-up", unit="step", leave=False)
        for _ in it:
            loss = self._translated_goal_loss(rng, self.cfg.goal_warmup_batch)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if net is not None:  # outside DDP's forward: average the gradients by hand
                import torch.distributed as dist

                for p in params:
                    if p.grad is None:
                        p.grad = torch.zeros_like(p)
                    dist.all_reduce(p.grad)
                    p.grad /= self.world_size
            if self.cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
            self.opt.step()
            losses.append(loss.item())
        return losses

    # -- validation, checkpoints ----------------------------------------------------------------------------

    def validate(self) -> dict:
        """Validation SR with the stop threshold tuned on the same run (never stopping on progress)."""
        pcfg = PolicyConfig(**{**self.policy_config.to_dict(), "stop_threshold": 1.0})
        agent = HettAgent(PolicyBatch(self.model, pcfg, self.device))
        with self.ema.applied(self.model):
            report = evaluate(agent, self.bench, self.val_tasks, self.cfg.val_split, self.cfg.eval_batch,
                              progress=self.cfg.progress and self.rank == 0, rank=self.rank,
                              world_size=self.world_size)
        self.model.train()
        best, table = tune_stop_threshold(report["episodes"], DEFAULT_THRESHOLDS)
        return {"stop_threshold": best, **table[best], "no_stop_sr_pct": report["summary"]["all"]["sr_pct"]}

    def _gather_buffer(self) -> list[Rollout]:
        if self.world_size == 1:
            return list(self.buffer)
        import torch.distributed as dist

        mine = [(r.task, r.poses, r.kind) for r in self.buffer]
        shards: list[Any] = [None] * self.world_size
        dist.all_gather_object(shards, mine)
        return [Rollout(t, p, k) for shard in shards for (t, p, k) in shard]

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
                "stop_threshold": self.stop_threshold, "history": self.history, "optimizer_groups": groups,
                "world_size": self.world_size}
        pcfg = PolicyConfig(**{**self.policy_config.to_dict(), "stop_threshold": self.stop_threshold})
        if with_state:  # the raw weights, to continue training; the average rides along in `extra`
            return save_checkpoint(self.out / f"{name}.safetensors", self.model, pcfg, meta, extra)
        with self.ema.applied(self.model):
            return save_checkpoint(self.out / f"{name}.safetensors", self.model, pcfg, meta, extra)

    # -- the loop -------------------------------------------------------------------------------------------------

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
        warm = []
        if iteration == 0 and self.cfg.goal_warmup_steps:
            warm = self.goal_warmup(self.cfg.goal_warmup_steps, rng, bar=self.cfg.progress and self.rank == 0)
        ids = self.iteration_tasks(iteration)
        teacher = self.teacher_rollouts(ids)
        student = self.student_rollouts(ids, self.cfg.eval_batch)
        self.buffer.extend(teacher)
        self.buffer.extend(student)
        t1 = time.perf_counter()
        losses = self.train_steps(self.cfg.steps_per_iter, rng, bar=self.cfg.progress and self.rank == 0)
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
            self.stop_threshold = val["stop_threshold"]
            self.save("best", iteration, with_state=False)
        self.save("last", iteration, with_state=True)
        if self.rank == 0:
            from hett_uav.io import write_json

            write_json(self.out / "train_log.json", {"config": self.cfg.to_dict(), "history": self.history}, indent=1)
        return row

    def fit(self, log=print) -> dict:
        """Run the remaining iterations; returns {"best_sr_pct", "stop_threshold", "history", "best"}."""
        for it in range(self.start_iteration, self.cfg.iterations):
            row = self.run_iteration(it)
            if self.rank == 0 and log is not None:
                v = row["val"]
                log(f"iter {it}: loss {row['loss_first']:.4f} -> {row['loss_last']:.4f}, "
                    f"{self.cfg.val_split} SR {v['sr_pct']:.1f}% NE {v['ne_m']:.1f} m "
                    f"(stop > {v['stop_threshold']:.2f}), {sum(row['seconds'].values()):.0f} s")
        return {"best_sr_pct": self.best.sr_pct, "stop_threshold": self.stop_threshold, "history": self.history,
                "best": str(self.out / "best.safetensors")}


def train(config: TrainConfig, log=print) -> dict:
    """Entry point: set up (DDP when launched by torchrun), train, clean up."""
    import torch.distributed as dist

    rank, world_size, device = init_distributed(config.device)
    try:
        trainer = Trainer(config, rank=rank, world_size=world_size, device=device)
        result = trainer.fit(log=log if rank == 0 else None)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return result


def load_config_file(path: str | Path) -> dict:
    """A JSON or YAML file of TrainConfig fields."""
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
        raise TrainError(f"{path}: a config file holds a mapping of TrainConfig fields")
    return data
