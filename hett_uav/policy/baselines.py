"""The baseline rows of the CityNav tables: Random, Seq2Seq, CMA, MGP, Human and Oracle.

* Random: a uniformly random CityNav action each step (STOP included), at most 500 actions.
* Seq2Seq (Anderson et al., VLN): instruction encoder (mean of token embeddings) + a GRU over
  [view feature; previous action] -> logits over the six actions.
* CMA (cross-modal attention, VLN-CE): a GRU over the view and previous action whose state attends
  over the instruction tokens and, with that context, over the 4 x 4 view cells; a second GRU -> logits.
  Both see the RGB-D view downsampled to 32 x 32 and are trained by teacher forcing on the lookahead
  teacher's actions (`citynav.teacher`) plus DAgger: their own rollouts, relabelled by the teacher from
  each visited pose along the reference path.
* MGP (map-based goal predictor, CityNav): a CNN over the 240 x 240 navigation map channels (view area,
  explored area, landmark polygons; `citynav.navmap`), conditioned on the instruction (FiLM), regresses
  the target in the 410 m frame; the agent flies towards it up to 50 m a step and stops within 5 m of
  it (at most 20 steps). Trained like HETT's coarse stage (demonstration states + its own rollouts,
  goal MSE). The released MGP also projects open-vocabulary detections of the target and surroundings
  onto the map; no such detector is available offline, so this MGP has the three geometric channels only.
* Human: replays the demonstration (the reference path), ending at its final point.
* Oracle: flies straight to the target, 50 m at a time, and stops on it.

Training (`BaselineTrainer`) is the shared DAgger loop (`dagger.DaggerTrainer`: rollout collection,
batching, the weights' moving average, validation, model selection, checkpoints, resume, DDP) with the
baselines' teacher and student rollouts, their inputs (32 x 32 views or navigation maps) and losses.

The learned baselines' networks are in `baseline_models.py`; they are saved as every policy is
(`checkpoint.save_checkpoint`: `NAME.safetensors` + `NAME.json` with kind, config and vocabulary; no pickle)
and loaded by `checkpoint.load_checkpoint(path, kind=...)`.
"""

from __future__ import annotations

import contextlib
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hett_uav.citynav.geo import wrap_pi
from hett_uav.citynav.navmap import NavigationMap, landmark_map
from hett_uav.citynav.tasks import Step, Task
from hett_uav.citynav.teacher import Action, apply_action, teacher_action, teacher_rollout
from hett_uav.policy.baseline_models import (
    N_ACTIONS,
    ActionPolicy,
    BaselineConfig,
    BaselineError,
    MGPNet,
    build_baseline,
)
from hett_uav.policy.dagger import (
    DaggerTrainer,
    LoopConfig,
    Rollout,
    TrainError,
    run_training,
    shifted_goal_sample,
    teacher_forced_poses,
)
from hett_uav.policy.text import Vocabulary

MAX_ACTIONS = 500
VIEW_PX = 32
MAP_PX = 240
MGP_INPUT_PX = 120
COARSE_STEP_M = 50.0
ARRIVE_M = 5.0
MAX_MACRO_STEPS = 20


# ---------------------------------------------------------------------------------------------------
# rule-based rows


class RandomAgent:
    """Uniform random discrete actions, seeded per episode (stable across batch sizes)."""

    name = "random"
    needs_observation = False
    max_calls = MAX_ACTIONS + 1

    def __init__(self, seed: int = 0):
        self.seed = seed

    def reset(self, tasks: Sequence[Task]) -> None:
        self._rngs = [random.Random(f"{self.seed}/{t.episode_id}") for t in tasks]
        self._n = [0] * len(tasks)

    def act(self, observations, poses) -> list[Step]:
        out = []
        for i, pose in enumerate(poses):
            a = Action(self._rngs[i].randrange(N_ACTIONS))
            self._n[i] += 1
            if a == Action.STOP or self._n[i] > MAX_ACTIONS:
                out.append(Step(tuple(pose), True, {"action": int(Action.STOP), "reason": "stop"}))
            else:
                out.append(Step(apply_action(tuple(pose), a), False, {"action": int(a)}))
        return out


class HumanAgent:
    """Replays the demonstration: the reference path point by point; final position = its end."""

    name = "human"
    needs_observation = False

    def __init__(self):
        self.max_calls = 1

    def reset(self, tasks: Sequence[Task]) -> None:
        self._paths = [t.reference_path() for t in tasks]
        self._k = [0] * len(tasks)
        self.max_calls = max(len(p) for p in self._paths) + 1

    def act(self, observations, poses) -> list[Step]:
        out = []
        for i, pose in enumerate(poses):
            self._k[i] += 1
            path = self._paths[i]
            if self._k[i] >= len(path):
                out.append(Step(tuple(pose), True, {"reason": "end_of_path"}))
                continue
            x, y, z = path[self._k[i]]
            yaw = math.atan2(y - pose[1], x - pose[0]) if math.hypot(x - pose[0], y - pose[1]) > 1e-9 else pose[3]
            out.append(Step((x, y, z, wrap_pi(yaw)), False, {}))
        return out


class OracleAgent:
    """Flies straight to the target, at most 50 m a step, and stops on it."""

    name = "oracle"
    needs_observation = False
    max_calls = MAX_MACRO_STEPS * 10

    def reset(self, tasks: Sequence[Task]) -> None:
        self._targets = [t.target_xy for t in tasks]

    def act(self, observations, poses) -> list[Step]:
        out = []
        for (gx, gy), pose in zip(self._targets, poses, strict=True):
            x, y, z, yaw = pose
            d = math.hypot(gx - x, gy - y)
            if d < 1e-6:
                out.append(Step(tuple(pose), True, {"reason": "at_target"}))
                continue
            s = min(COARSE_STEP_M, d)
            b = math.atan2(gy - y, gx - x)
            out.append(Step((x + s * math.cos(b), y + s * math.sin(b), z, b), False, {}))
        return out


# ---------------------------------------------------------------------------------------------------
# observations and maps


def small_view(obs) -> np.ndarray:
    """Observation -> (4, 32, 32) float32: RGB / 255 and depth / 200, area-averaged."""
    rgb = cv2.resize(obs.rgb, (VIEW_PX, VIEW_PX), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    depth = cv2.resize(obs.depth_m, (VIEW_PX, VIEW_PX), interpolation=cv2.INTER_AREA) / 200.0
    return np.concatenate([rgb.transpose(2, 0, 1), depth[None]], 0).astype(np.float32)


def nav_maps_along(task: Task, poses: Sequence[Sequence[float]]) -> np.ndarray:
    """(T, 3, 120, 120) uint8 navigation maps (view, explored, landmark) after each pose, 2 x 2 max-pooled."""
    nm = NavigationMap(task.frame, task.landmarks)
    out = []
    for p in poses:
        nm.update(p)
        a = nm.as_array()
        a = a.reshape(3, MGP_INPUT_PX, 2, MGP_INPUT_PX, 2).max(axis=(2, 4))
        out.append((a > 0.5).astype(np.uint8))
    return np.stack(out)


# ---------------------------------------------------------------------------------------------------
# agents driven by the evaluator


class ActionAgent:
    """Seq2Seq / CMA: greedy actions, at most 500."""

    needs_observation = True
    max_calls = MAX_ACTIONS + 1

    def __init__(self, model: ActionPolicy, device="cpu"):
        self.model = model.eval().to(device)
        self.name = model.config.kind
        self.device = torch.device(device)

    @torch.inference_mode()
    def reset(self, tasks: Sequence[Task]) -> None:
        self._e, self._m = self.model.encode_text([t.instruction for t in tasks], self.device)
        self._state = self.model.init_state(len(tasks), self.device)
        self._prev = torch.full((len(tasks),), N_ACTIONS, dtype=torch.long, device=self.device)
        self._n = [0] * len(tasks)

    @torch.inference_mode()
    def act(self, observations, poses) -> list[Step]:
        live = [i for i, o in enumerate(observations) if o is not None]
        out: list[Step] = [Step(tuple(p), True, {"reason": "stop"}) for p in poses]
        if not live:
            return out
        idx = torch.tensor(live, device=self.device)
        views = torch.from_numpy(np.stack([small_view(observations[i]) for i in live])).to(self.device)
        state = [s[idx] for s in self._state]
        logits, state = self.model.step(views, self._prev[idx], self._e[idx], self._m[idx], state)
        for s_all, s_new in zip(self._state, state, strict=True):
            s_all[idx] = s_new
        acts = logits.argmax(-1)
        self._prev[idx] = acts
        for k, i in enumerate(live):
            a = Action(int(acts[k]))
            self._n[i] += 1
            if a == Action.STOP or self._n[i] > MAX_ACTIONS:
                out[i] = Step(tuple(poses[i]), True, {"action": int(Action.STOP), "reason": "stop"})
            else:
                out[i] = Step(apply_action(tuple(poses[i]), a), False, {"action": int(a)})
        return out


class MGPAgent:
    """MGP: re-predict the goal from the navigation map each step; fly to it; stop on arrival."""

    name = "mgp"
    needs_observation = False
    max_calls = MAX_MACRO_STEPS + 1

    def __init__(self, model: MGPNet, device="cpu"):
        self.model = model.eval().to(device)
        self.device = torch.device(device)

    def reset(self, tasks: Sequence[Task]) -> None:
        self._tasks = list(tasks)
        self._maps = [NavigationMap(t.frame, t.landmarks)
                      for t in tasks]
        self._n = [0] * len(tasks)

    @torch.inference_mode()
    def act(self, observations, poses) -> list[Step]:
        arrays = []
        for nm, p in zip(self._maps, poses, strict=True):
            nm.update(p)
            a = nm.as_array().reshape(3, MGP_INPUT_PX, 2, MGP_INPUT_PX, 2).max(axis=(2, 4))
            arrays.append((a > 0.5).astype(np.float32))
        goal = self.model(torch.from_numpy(np.stack(arrays)).to(self.device),
                          [t.instruction for t in self._tasks]).cpu().numpy()
        out = []
        for i, (t, pose) in enumerate(zip(self._tasks, poses, strict=True)):
            gx, gy = t.frame.unit_to_xy(float(goal[i, 0]), float(goal[i, 1]))
            x, y, z, yaw = pose
            d = math.hypot(gx - x, gy - y)
            info = {"goal_xy_map": [round(gx, 3), round(gy, 3)]}
            self._n[i] += 1
            if d <= ARRIVE_M or self._n[i] > MAX_MACRO_STEPS:
                out.append(Step(tuple(pose), True, {**info, "reason": "arrived" if d <= ARRIVE_M else "max_steps"}))
                continue
            s = min(COARSE_STEP_M, d)
            b = math.atan2(gy - y, gx - x)
            out.append(Step((x + s * math.cos(b), y + s * math.sin(b), z, b), False, info))
        return out


def make_agent(kind: str, model: nn.Module | None = None, device="cpu", seed: int = 0):
    """The evaluation agent of a baseline row."""
    if kind == "random":
        return RandomAgent(seed)
    if kind == "human":
        return HumanAgent()
    if kind == "oracle":
        return OracleAgent()
    if kind in ("seq2seq", "cma"):
        return ActionAgent(model, device)
    if kind == "mgp":
        return MGPAgent(model, device)
    raise BaselineError(f"unknown baseline {kind!r}")


# ---------------------------------------------------------------------------------------------------
# training: the shared DAgger loop with the baselines' rollouts and losses


@dataclass
class BaselineTrainConfig(LoopConfig):
    """A baseline's training run: the loop's settings (smaller defaults) and the baseline's own."""

    kind: str = "mgp"
    out: str = "runs/mgp"
    iterations: int = 4
    batch_size: int = 16
    lr: float = 1e-3
    max_train_actions: int = 200  # teacher/student sequences are cut here for training
    model: dict = field(default_factory=dict)  # BaselineConfig overrides

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.max_train_actions < 1:
            raise TrainError(f"max_train_actions must be at least 1, got {self.max_train_actions}")
        if self.goal_warmup_steps and self.kind != "mgp":
            raise TrainError(f"the goal warm-up applies to hett and mgp, not {self.kind} (goal_warmup_steps must be 0)")
        if not isinstance(self.model, dict) or "kind" in self.model:
            raise TrainError("model overrides must be a mapping of BaselineConfig fields other than kind")
        try:
            BaselineConfig.from_dict({"kind": self.kind, **self.model})
        except BaselineError as e:
            raise TrainError(str(e)) from e


class BaselineTrainer(DaggerTrainer):
    """DAgger for the learned baselines (`dagger.DaggerTrainer`): Seq2Seq / CMA learn the lookahead
    teacher's actions along their sequences, MGP the target from its navigation maps; the first iteration
    is pure teacher forcing."""

    student_from_iteration = 1

    @property
    def kind(self) -> str:
        return self.cfg.kind

    def build_model(self, vocab: Vocabulary) -> nn.Module:
        return build_baseline(BaselineConfig(kind=self.cfg.kind, **self.cfg.model), vocab)

    # rollouts --------------------------------------------------------------------------------------
    def _views(self, task: Task, poses) -> np.ndarray:
        r = self.bench.renderer(task.map_name)
        return np.stack([small_view(r.render(*p)) for p in poses]).astype(np.float16)

    def prepare_features(self, task: Task, rollout: Rollout) -> None:
        """MGP: the (T, 3, 120, 120) uint8 navigation maps after each pose; Seq2Seq / CMA: the (T, 4, 32, 32)
        float16 views."""
        if self.cfg.kind == "mgp":
            rollout.feats = nav_maps_along(task, rollout.poses)
        else:
            rollout.feats = self._views(task, rollout.poses)

    def teacher_rollout(self, ti: int) -> Rollout:
        task = self.train_tasks[ti]
        if self.cfg.kind == "mgp":
            return Rollout(ti, np.asarray(teacher_forced_poses(task), dtype=np.float64), "teacher")
        actions, poses = teacher_rollout(task.start, task.reference_path(), max_actions=self.cfg.max_train_actions)
        n = min(len(actions), len(poses), self.cfg.max_train_actions)
        actions, poses = actions[:n], poses[:n]
        return Rollout(ti, np.asarray(poses, dtype=np.float64), "teacher", actions=np.array(actions),
                       prev_actions=np.array([N_ACTIONS] + actions[:-1]))

    def _goal_label(self, task: Task) -> np.ndarray:
        u, v = task.frame.xy_to_unit(*task.target_xy)
        return np.clip([u, v], 0.0, 1.0).astype(np.float32)

    def student_agent(self):
        agent = make_agent(self.cfg.kind, self.model, self.device)
        if self.cfg.kind != "mgp":
            agent.max_calls = self.cfg.max_train_actions
        return contextlib.nullcontext(agent)

    def student_rollout(self, ti: int, flight, agent, k: int) -> Rollout | None:
        """The visited poses, relabelled by the teacher (actions) or the target (goal)."""
        poses = [flight.trajectory[j] for j in flight.decision_at]
        if not poses:
            return None
        if self.cfg.kind == "mgp":
            return Rollout(ti, np.asarray(poses, dtype=np.float64), "student")
        path = self.train_tasks[ti].reference_path()
        idx, labels = 0, []
        for p in poses:
            a, idx = teacher_action(p, path, idx)
            labels.append(int(a))
        acts = [int(pr.get("action", 0)) for pr in flight.decisions][: len(poses)]
        return Rollout(ti, np.asarray(poses, dtype=np.float64), "student", actions=np.array(labels),
                       prev_actions=np.array([N_ACTIONS] + acts[:-1]))

    # training --------------------------------------------------------------------------------------
    def batch_loss(self, rows: Sequence[Rollout], rng) -> torch.Tensor:
        """MGP: goal MSE at one random state of each rollout; Seq2Seq / CMA: cross-entropy of the teacher's
        actions over whole sequences (padding ignored)."""
        dev = self.device
        texts = [self.train_tasks[r.task].instruction for r in rows]
        if self.cfg.kind == "mgp":
            maps, goals = [], []
            for r in rows:
                maps.append(r.feats[int(rng.integers(len(r.feats)))])
                goals.append(self._goal_label(self.train_tasks[r.task]))
            pred = self.net(torch.from_numpy(np.stack(maps)).float().to(dev), texts)
            return F.mse_loss(pred, torch.from_numpy(np.stack(goals)).to(dev))
        t = max(len(r.actions) for r in rows)
        b = len(rows)
        views = torch.zeros(b, t, 4, VIEW_PX, VIEW_PX)
        prev = torch.full((b, t), N_ACTIONS, dtype=torch.long)
        labels = torch.full((b, t), -100, dtype=torch.long)
        for k, r in enumerate(rows):
            n = len(r.actions)
            views[k, :n] = torch.from_numpy(r.feats.astype(np.float32))
            prev[k, :n] = torch.from_numpy(r.prev_actions)
            labels[k, :n] = torch.from_numpy(r.actions)
        labels = labels.to(dev)
        logits = self.net(views.to(dev), prev.to(dev), texts, labels >= 0)
        return F.cross_entropy(logits.reshape(-1, N_ACTIONS), labels.reshape(-1), ignore_index=-100)

    def warmup_loss(self, rng: np.random.Generator) -> torch.Tensor:
        """MGP: the goal from the landmark channel alone (view and explored empty, as before the first
        step) on translated copies of the training problems, the same augmentation HETT's warm-up uses.
        Seq2Seq and CMA have none: the shared loop's refusal (their configs refuse goal_warmup_steps)."""
        if self.cfg.kind != "mgp":
            return super().warmup_loss(rng)
        n = min(self.cfg.goal_warmup_batch, len(self.train_tasks))
        tasks = [self.train_tasks[i] for i in rng.choice(len(self.train_tasks), size=n, replace=False)]
        maps, goals = [], []
        for t in tasks:
            polys, g = shifted_goal_sample(t, rng)
            a = np.zeros((3, MGP_INPUT_PX, MGP_INPUT_PX), np.float32)
            lm = landmark_map(polys, t.frame.with_size_px(MAP_PX))
            a[2] = lm.reshape(MGP_INPUT_PX, 2, MGP_INPUT_PX, 2).max(axis=(1, 3)) > 0.5
            maps.append(a)
            goals.append(g)
        pred = self.model(torch.from_numpy(np.stack(maps)).to(self.device), [t.instruction for t in tasks])
        return F.mse_loss(pred, torch.from_numpy(np.stack(goals)).to(self.device))

    def validation_agent(self):
        return make_agent(self.cfg.kind, self.model, self.device)


def train_baseline(config: BaselineTrainConfig, log=print) -> dict:
    """Entry point: set up (DDP when launched by torchrun), train, clean up."""
    return run_training(BaselineTrainer, config, log)
