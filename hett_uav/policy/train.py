"""DAgger training of the HETT network: HETT's part of the shared loop (`dagger.DaggerTrainer`).

The loop (rollout collection, batching, the weights' moving average, validation, model selection,
checkpoints, resume, DDP under torchrun) is shared with the baselines; this module supplies HETT's part.

What HETT supplies:
  * teacher rollouts: the states of the demonstration (the reference path sampled every
    `teacher_spacing_m`, at most `max_states` of them, facing the direction of travel);
  * student rollouts: the network flies the episode as `HettAgent` (`PolicyBatch`, the control rule the
    evaluator and the onboard agent use), recording the pose of every decision it took;
  * the loss: the teacher relabels every visited state (`citynav.teacher.hett_labels`: the goal
    normalised in the 410 m frame, the relative heading as (sin, cos), progress = clip(1 - d / 100 m,
    0, 1)); loss 2.0 goal + 1.5 heading + 0.1 progress on whole rollouts, plus, with `goal_aux_batch`,
    the goal loss on translated problems (the goal warm-up's loss);
  * validation with the stop threshold tuned from one run (`evaluate.tune_stop_threshold`); the best
    validation SR is kept as `best.safetensors` with that threshold in its policy config.

Speed on CPUs: with `freeze_visual` (the default) the Darknet encoder keeps its initial (or loaded
Darknet) weights, its batch-norm statistics calibrated once on training views, so each visited state is
encoded once (teacher states once per episode, student states by a hook during the rollout itself) and
training only runs the rest of the network on the cached 7 x 7 feature maps, which it hands to the model
as `HettBatch.view_features`. `freeze_visual=False` trains end to end, re-rendering every view (for GPUs).

`view_path_init` (a `hett-uav train-viewpath` file) turns on HETT's view path
token (`HettConfig.view_path`) with those weights; with `freeze_visual` it is frozen too and its heatmap
logits are cached per visited state like the Darknet features (`HettBatch.view_heatmap`). With the model
override `view_encoder="viewpath"` the view path is the only view encoder (no Darknet): its pooled feature
maps are the cached features.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields

import numpy as np
import torch

from hett_uav.citynav.env import Flight
from hett_uav.citynav.geo import Pose, wrap_pi
from hett_uav.citynav.tasks import Task
from hett_uav.citynav.teacher import hett_labels
from hett_uav.policy.dagger import (
    DaggerTrainer,
    LoopConfig,
    Rollout,
    TrainError,
    buffer_from_tensors,
    buffer_to_tensors,
    init_distributed,
    load_config_file,
    run_training,
    shifted_goal_sample,
    teacher_forced_poses,
)
from hett_uav.policy.darknet import calibrate_batch_norm
from hett_uav.policy.evaluate import DEFAULT_THRESHOLDS, HettAgent, tune_stop_threshold
from hett_uav.policy.model import HettBatch, HettConfig, HettModel, HettTargets, preprocess_view
from hett_uav.policy.policy import PolicyBatch, PolicyConfig
from hett_uav.policy.text import Vocabulary

__all__ = ["TrainConfig", "TrainError", "Trainer", "Rollout", "buffer_from_tensors", "buffer_to_tensors",
           "init_distributed", "load_config_file", "near_target_walk", "shifted_goal_sample", "teacher_forced_poses",
           "teacher_labels", "train"]


@dataclass
class TrainConfig(LoopConfig):
    """Everything a HETT training run depends on (the loop's settings and HETT's); saved in every
    checkpoint's meta."""

    freeze_visual: bool = True
    darknet_weights: str = ""
    visual_init: str = ""  # a `hett-uav pretrain-visual` result loaded into the Darknet before freezing it
    view_path_init: str = ""  # a trained view path (`save_viewpath`'s file or a HETT checkpoint's): HETT reads it
    teacher_spacing_m: float = 50.0
    goal_aux_batch: int = 0  # translated goal problems added to every DAgger step's loss (0 = none)
    max_states: int = 20
    model: dict = field(default_factory=dict)  # HettConfig overrides
    policy: dict = field(default_factory=dict)  # PolicyConfig overrides

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.max_states < 1:
            raise TrainError(f"max_states must be at least 1, got {self.max_states}")
        if self.goal_aux_batch < 0:
            raise TrainError(f"goal_aux_batch must be >= 0, got {self.goal_aux_batch}")
        if self.teacher_spacing_m <= 0:
            raise TrainError(f"teacher_spacing_m must be positive, got {self.teacher_spacing_m}")
        for what, cls, overrides in (("model", HettConfig, self.model), ("policy", PolicyConfig, self.policy)):
            if not isinstance(overrides, dict):
                raise TrainError(f"{what} overrides must be a mapping of {cls.__name__} fields")
            unknown = sorted(set(overrides) - {f.name for f in fields(cls)})
            if unknown:
                raise TrainError(f"unknown {what} config fields {unknown} (see {cls.__name__})")
            if what == "model" and self.view_path_init:  # the loaded view path turns view_path on
                overrides = {**overrides, "view_path": True}
            cls(**overrides)  # range checks raise their own HettError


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


class _FeatureRecorder:
    """A `HettAgent` whose network calls are recorded: per episode, the visual feature map (and view path
    logits) of every view the network encoded (`capture` is the policy's `visual_hook`, once per act())."""

    def __init__(self, agent: HettAgent, max_steps: int, record: bool = True, record_heatmaps: bool = False):
        self.agent, self.max_steps, self.record = agent, max_steps, record
        self.record_heatmaps = record_heatmaps
        self.name, self.needs_observation, self.max_calls = agent.name, agent.needs_observation, agent.max_calls
        self.captured: list[torch.Tensor] = []
        self.captured_heatmaps: list[torch.Tensor] = []  # the view path's logits, with `captured`
        self.feats: list[list[torch.Tensor]] = []
        self.heatmaps: list[list[torch.Tensor]] = []

    def capture(self, o: torch.Tensor, logits: torch.Tensor | None) -> None:
        self.captured.append(o)
        if logits is not None:
            self.captured_heatmaps.append(logits)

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
# the trainer


class Trainer(DaggerTrainer):
    """HETT's DAgger run (`dagger.DaggerTrainer` with HETT's rollouts, features, loss and validation)."""

    kind = "hett"

    def __init__(self, config: TrainConfig, bench=None, train_tasks: list[Task] | None = None,
                 val_tasks: list[Task] | None = None, rank: int = 0, world_size: int = 1,
                 device: torch.device | str = "cpu"):
        self.policy_config = PolicyConfig(**config.policy)
        self.stop_threshold = self.policy_config.stop_threshold
        self._landmark_cache: dict[int, torch.Tensor] = {}
        super().__init__(config, bench, train_tasks, val_tasks, rank, world_size, device)

    # -- the network ----------------------------------------------------------------------------------------

    def build_model(self, vocab: Vocabulary) -> HettModel:
        cfg = self.cfg
        vp_init = self._load_view_path(vocab) if cfg.view_path_init else None
        model_cfg = dict(cfg.model)
        if vp_init is not None:
            model_cfg.update(view_path=True, view_path_config=vp_init.config.to_dict())
        model = HettModel(HettConfig(**model_cfg), vocab)
        if vp_init is not None:
            model.viewpath.load_state_dict(vp_init.state_dict())
        if model.darknet is None:
            if cfg.darknet_weights or cfg.visual_init:
                raise TrainError("--darknet-weights / --visual-init need the Darknet: the model's view_encoder is "
                                 "'viewpath'")
            if cfg.freeze_visual and vp_init is None:
                raise TrainError("view_encoder 'viewpath' with a frozen encoder needs a trained view path "
                                 "(--view-path-init), or --train-visual to train it end to end")
        if cfg.darknet_weights:
            from hett_uav.policy.darknet import load_darknet_weights

            load_darknet_weights(model.darknet, cfg.darknet_weights)
        if cfg.visual_init:
            from hett_uav.policy.pretrain import PretrainError, load_visual_init

            try:
                load_visual_init(model.darknet, cfg.visual_init)
            except PretrainError as e:
                raise TrainError(str(e)) from e
        return model

    def _load_view_path(self, vocab: Vocabulary):
        """The `view_path_init` view path; its vocabulary must be HETT's (both built from train_seen)."""
        from hett_uav.policy.checkpoint import load_trained_view_path
        from hett_uav.policy.viewpath import ViewPathError

        try:
            net = load_trained_view_path(self.cfg.view_path_init)
        except ViewPathError as e:
            raise TrainError(str(e)) from e
        if net.text.vocab.words != vocab.words:
            raise TrainError(f"view path {self.cfg.view_path_init} was trained with another vocabulary than "
                             f"these training instructions' ({len(net.text.vocab)} vs {len(vocab)} words)")
        if self.cfg.model.get("view_path") is False:
            raise TrainError("view_path_init given but the model overrides say view_path false")
        return net

    def prepare_model(self) -> None:
        cfg = self.cfg
        self.darknet = self.model.darknet
        self.cache_heatmaps = cfg.freeze_visual and self.model.viewpath is not None
        if cfg.freeze_visual:
            for enc in self._visual_encoders():
                enc.requires_grad_(False)
                enc.eval()
        self._calibrated = (bool(cfg.darknet_weights or cfg.visual_init) or not cfg.freeze_visual
                            or self.darknet is None)

    def _visual_encoders(self) -> list[torch.nn.Module]:
        return [m for m in (self.darknet, self.model.viewpath) if m is not None]

    def train_mode(self, on: bool = True) -> None:
        self.model.train(on)
        if self.cfg.freeze_visual:
            for enc in self._visual_encoders():
                enc.eval()

    def checkpoint_meta(self) -> dict:
        return {"stop_threshold": self.stop_threshold}

    def restore(self, meta: dict) -> None:
        self.stop_threshold = float(meta["stop_threshold"])
        self._calibrated = True

    def saved_policy_config(self) -> PolicyConfig:
        return PolicyConfig(**{**self.policy_config.to_dict(), "stop_threshold": self.stop_threshold})

    def result(self) -> dict:
        return {"stop_threshold": self.stop_threshold}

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

    def _visual(self, task: Task, views: torch.Tensor, poses: np.ndarray) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(T, C, 7, 7) float16 feature maps and, with a view path, (T, G*G) float16 logits of a rollout's
        preprocessed views, for the task's instruction (`HettModel.encode_visual`, as the policy runs it)."""
        tokens = {k: v.to(self.device) for k, v in self.model.tokenize([task.instruction]).items()}
        alt = torch.as_tensor(np.asarray(poses)[:, 2] - task.ground_level_m, dtype=torch.float32)
        feats, heat = [], []
        with torch.no_grad():
            for lo in range(0, len(views), 16):
                v = views[lo: lo + 16].to(self.device)
                rep = {k: t.expand(len(v), *t.shape[1:]) for k, t in tokens.items()}
                o, logits = self.model.encode_visual(v, alt[lo: lo + 16].to(self.device), rep)
                feats.append(o)
                if logits is not None:
                    heat.append(logits)
        return (torch.cat(feats).to(torch.float16).cpu(),
                torch.cat(heat).to(torch.float16).cpu() if heat else None)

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

    def prepare_features(self, task: Task, rollout: Rollout) -> None:
        """The frozen encoder's (T, C, 7, 7) float16 feature maps of the rollout's views and, with a frozen
        view path, its (T, G*G) heatmap logits, from one rendering (nothing when the encoder is trained: its
        views are rendered for every batch)."""
        if not self.cfg.freeze_visual:
            return
        rollout.feats, rollout.heatmaps = self._visual(task, self.render_views(task, rollout.poses), rollout.poses)

    def has_features(self, rollout: Rollout) -> bool:
        if not self.cfg.freeze_visual:
            return True
        return rollout.feats is not None and (not self.cache_heatmaps or rollout.heatmaps is not None)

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
        self.prepare_features(task, r)
        return r

    def teacher_rollout(self, ti: int) -> Rollout:
        task = self.train_tasks[ti]
        poses = teacher_forced_poses(task, self.cfg.teacher_spacing_m, self.cfg.max_states)
        return Rollout(ti, np.asarray(poses, dtype=np.float64), "teacher")

    def teacher_rollouts(self, task_ids: Sequence[int]) -> list[Rollout]:
        self.ensure_calibrated([ti for ti in task_ids if ti not in self._teacher_cache])
        return super().teacher_rollouts(task_ids)

    @contextlib.contextmanager
    def student_agent(self) -> Iterator[_FeatureRecorder]:
        """`HettAgent` on the network with its rollout stop threshold; frozen, the policy's visual hook records
        the feature map (and heatmap) of every view it encodes."""
        pcfg = self.saved_policy_config()
        policy = PolicyBatch(self.model, pcfg, self.device)
        agent = _FeatureRecorder(HettAgent(policy), pcfg.max_steps,
                                 record=self.cfg.freeze_visual, record_heatmaps=self.cache_heatmaps)
        policy.visual_hook = agent.capture
        yield agent

    def student_rollout(self, ti: int, flight: Flight, agent: _FeatureRecorder, k: int) -> Rollout | None:
        """The pose (and, frozen, the recorded features) of every decision the network took."""
        max_steps = agent.agent.policy.config.max_steps
        poses = [flight.trajectory[j] for j in flight.decision_at[:max_steps]]
        if not poses:
            return None
        feats, hms = agent.feats[k], agent.heatmaps[k]
        stacked = torch.stack(feats) if self.cfg.freeze_visual and feats else None
        heat = torch.stack(hms) if self.cache_heatmaps and hms else None
        return Rollout(ti, np.array(poses), "student", stacked, heat)

    # -- batches and losses ---------------------------------------------------------------------------------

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

    def batch_loss(self, rows: Sequence[Rollout], rng: np.random.Generator) -> torch.Tensor:
        batch, targets = self.make_batch(rows)
        loss = self.net(batch, targets).loss
        if self.cfg.goal_aux_batch:
            loss = loss + self._translated_goal_loss(rng, self.cfg.goal_aux_batch)
        return loss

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

    def warmup_loss(self, rng: np.random.Generator) -> torch.Tensor:
        """The coarse stage's goal alone (no history yet, as at an episode's first step) on translated copies
        of the training problems; cheap (no views), so it runs many more samples than DAgger can."""
        return self._translated_goal_loss(rng, self.cfg.goal_warmup_batch)

    # -- validation -----------------------------------------------------------------------------------------

    def validation_agent(self) -> HettAgent:
        """The network never stopping on progress (stop threshold 1), so one run tunes the threshold."""
        pcfg = PolicyConfig(**{**self.policy_config.to_dict(), "stop_threshold": 1.0})
        return HettAgent(PolicyBatch(self.model, pcfg, self.device))

    def score_validation(self, report: dict) -> dict:
        """Validation SR with the stop threshold tuned on the same run."""
        best, table = tune_stop_threshold(report["episodes"], DEFAULT_THRESHOLDS)
        return {"stop_threshold": best, **table[best], "no_stop_sr_pct": report["summary"]["all"]["sr_pct"]}

    def on_best(self, val: dict) -> None:
        self.stop_threshold = val["stop_threshold"]


def train(config: TrainConfig, log=print) -> dict:
    """Entry point: set up (DDP when launched by torchrun), train, clean up."""
    return run_training(Trainer, config, log)
