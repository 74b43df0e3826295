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

The learned baselines' networks are in `baseline_models.py`; they are saved as every policy is
(`checkpoint.save_checkpoint`: `NAME.safetensors` + `NAME.json` with kind, config and vocabulary; no pickle)
and loaded by `checkpoint.load_checkpoint(path, kind=...)`.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hett_uav.citynav.geo import wrap_pi
from hett_uav.citynav.navmap import NavigationMap, landmark_map
from hett_uav.citynav.tasks import Benchmark, Step, Task, select
from hett_uav.citynav.teacher import Action, apply_action, teacher_action, teacher_rollout
from hett_uav.policy.baseline_models import (
    N_ACTIONS,
    ActionPolicy,
    BaselineConfig,
    BaselineError,
    MGPNet,
    build_baseline,
)
from hett_uav.policy.checkpoint import save_checkpoint
from hett_uav.policy.dagger import BestKeeper, fly_students, shifted_goal_sample, teacher_forced_poses
from hett_uav.policy.evaluate import evaluate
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
        self.name = model.cfg.kind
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
# training: teacher forcing + DAgger


@dataclass
class BaselineTrainConfig:
    kind: str = "mgp"
    out: str = "runs/mgp"
    data: str | None = None
    refined: bool = True
    iterations: int = 4
    episodes_per_iter: int = 128
    steps_per_iter: int = 150
    batch_size: int = 16
    lr: float = 1e-3
    seed: int = 0
    val_split: str = "val_unseen"
    val_episodes: int = 64
    max_train_actions: int = 200  # teacher/student sequences are cut here for training
    goal_warmup_steps: int = 0  # MGP: goal steps on translated landmark maps first (as HETT's warm-up)
    progress: bool = True
    model: dict = field(default_factory=dict)


@dataclass
class _Seq:
    task: int
    inputs: np.ndarray  # views (T, 4, 32, 32) float16 or maps (T, 3, 120, 120) uint8
    labels: np.ndarray  # actions (T,) or goals (T, 2)
    prev: np.ndarray | None = None  # previous actions (T,)


class BaselineTrainer:
    """DAgger for the learned baselines; mirrors `train.Trainer` at a smaller scale."""

    def __init__(self, cfg: BaselineTrainConfig, bench: Benchmark | None = None, train_tasks=None, val_tasks=None):
        self.cfg = cfg
        if bench is None:
            from hett_uav.citynav.cache import ensure_data

            bench = Benchmark(ensure_data(cfg.data), refined=cfg.refined)
        self.bench = bench
        self.train_tasks = train_tasks if train_tasks is not None else bench.tasks("train_seen")
        self.val_tasks = val_tasks if val_tasks is not None else select(
            bench.tasks(cfg.val_split), cfg.val_episodes or None, seed=cfg.seed)
        torch.manual_seed(cfg.seed)
        vocab = Vocabulary.build(t.instruction for t in self.train_tasks)
        self.model = build_baseline(BaselineConfig(kind=cfg.kind, **cfg.model), vocab)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=0.01)
        self.buffer: list[_Seq] = []
        self.history: list[dict] = []
        self.out = Path(cfg.out)

    # rollouts --------------------------------------------------------------------------------------
    def _views(self, task: Task, poses) -> np.ndarray:
        r = self.bench.renderer(task.map_name)
        return np.stack([small_view(r.render(*p)) for p in poses]).astype(np.float16)

    def teacher_seq(self, ti: int) -> _Seq:
        task = self.train_tasks[ti]
        if self.cfg.kind == "mgp":
            poses = teacher_forced_poses(task)
            return _Seq(ti, nav_maps_along(task, poses), self._goal_labels(task, len(poses)))
        actions, poses = teacher_rollout(task.start, task.reference_path(), max_actions=self.cfg.max_train_actions)
        n = min(len(actions), len(poses), self.cfg.max_train_actions)
        actions, poses = actions[:n], poses[:n]
        prev = np.array([N_ACTIONS] + actions[:-1])
        return _Seq(ti, self._views(task, poses), np.array(actions), prev)

    def _goal_labels(self, task: Task, n: int) -> np.ndarray:
        u, v = task.frame.xy_to_unit(*task.target_xy)
        return np.tile(np.clip([u, v], 0.0, 1.0), (n, 1)).astype(np.float32)

    def student_seqs(self, ids: list[int]) -> list[_Seq]:
        """The model's own rollouts; every visited pose relabelled by the teacher (actions) or the target (goal)."""
        tasks = [self.train_tasks[i] for i in ids]
        agent = make_agent(self.cfg.kind, self.model)
        limit = self.cfg.max_train_actions
        if self.cfg.kind != "mgp":
            agent.max_calls = limit
        flights = fly_students(agent, self.bench, tasks, batch_size=16)
        self.model.train()
        out = []
        for ti, task, f in zip(ids, tasks, flights, strict=True):
            poses = [f.trajectory[k] for k in f.decision_at]
            if not poses:
                continue
            if self.cfg.kind == "mgp":
                out.append(_Seq(ti, nav_maps_along(task, poses), self._goal_labels(task, len(poses))))
                continue
            path = task.reference_path()
            idx, labels = 0, []
            for p in poses:
                a, idx = teacher_action(p, path, idx)
                labels.append(int(a))
            acts = [int(pr.get("action", 0)) for pr in f.decisions][: len(poses)]
            prev = np.array([N_ACTIONS] + acts[:-1])
            out.append(_Seq(ti, self._views(task, poses), np.array(labels), prev))
        return out

    # training --------------------------------------------------------------------------------------
    def _loss(self, seqs: list[_Seq]) -> torch.Tensor:
        texts = [self.train_tasks[s.task].instruction for s in seqs]
        if self.cfg.kind == "mgp":
            maps, goals, rep = [], [], []
            for s, t in zip(seqs, texts, strict=True):
                k = random.randrange(len(s.inputs))
                maps.append(s.inputs[k])
                goals.append(s.labels[k])
                rep.append(t)
            pred = self.model(torch.from_numpy(np.stack(maps)).float(), rep)
            return F.mse_loss(pred, torch.from_numpy(np.stack(goals)))
        t = max(len(s.labels) for s in seqs)
        b = len(seqs)
        views = torch.zeros(b, t, 4, VIEW_PX, VIEW_PX)
        prev = torch.full((b, t), N_ACTIONS, dtype=torch.long)
        labels = torch.full((b, t), -100, dtype=torch.long)
        for k, s in enumerate(seqs):
            n = len(s.labels)
            views[k, :n] = torch.from_numpy(s.inputs.astype(np.float32))
            prev[k, :n] = torch.from_numpy(s.prev)
            labels[k, :n] = torch.from_numpy(s.labels)
        logits = self.model(views, prev, texts, labels >= 0)
        return F.cross_entropy(logits.reshape(-1, N_ACTIONS), labels.reshape(-1), ignore_index=-100)

    def train_steps(self, n: int, bar: bool = False) -> list[float]:
        self.model.train()
        losses = []
        it = range(n)
        if bar:
            from tqdm import tqdm

            it = tqdm(it, desc=f"train {self.cfg.kind}", unit="step", leave=False)
        for _ in it:
            seqs = random.sample(self.buffer, min(self.cfg.batch_size, len(self.buffer)))
            loss = self._loss(seqs)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
            self.opt.step()
            losses.append(loss.item())
        return losses

    def goal_warmup(self, n_steps: int, rng: np.random.Generator) -> list[float]:
        """MGP: the goal from the landmark channel alone (view and explored empty, as before the first
        step) on translated copies of the training problems, the same augmentation HETT's warm-up uses."""
        self.model.train()
        losses = []
        for _ in range(n_steps):
            ids = rng.choice(len(self.train_tasks), size=min(32, len(self.train_tasks)), replace=False)
            tasks = [self.train_tasks[i] for i in ids]
            maps, goals = [], []
            for t in tasks:
                polys, g = shifted_goal_sample(t, rng)
                a = np.zeros((3, MGP_INPUT_PX, MGP_INPUT_PX), np.float32)
                lm = landmark_map(polys, t.frame.with_size_px(MAP_PX))
                a[2] = lm.reshape(MGP_INPUT_PX, 2, MGP_INPUT_PX, 2).max(axis=(1, 3)) > 0.5
                maps.append(a)
                goals.append(g)
            pred = self.model(torch.from_numpy(np.stack(maps)), [t.instruction for t in tasks])
            loss = F.mse_loss(pred, torch.from_numpy(np.stack(goals)))
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
            self.opt.step()
            losses.append(loss.item())
        return losses

    def validate(self) -> dict:
        rep = evaluate(make_agent(self.cfg.kind, self.model), self.bench, self.val_tasks, self.cfg.val_split)
        self.model.train()
        return rep["summary"]["all"]

    def fit(self, log=print) -> dict:
        best = BestKeeper()
        for it in range(self.cfg.iterations):
            t0 = time.perf_counter()
            random.seed(self.cfg.seed * 1000 + it)
            torch.manual_seed(self.cfg.seed * 1000 + it)
            rng = np.random.default_rng([self.cfg.seed, it])
            if it == 0 and self.cfg.kind == "mgp" and self.cfg.goal_warmup_steps:
                warm = self.goal_warmup(self.cfg.goal_warmup_steps, rng)
                if log is not None:
                    log(f"mgp goal warm-up: loss {warm[0]:.4f} -> {np.mean(warm[-20:]):.4f}")
            ids = sorted(rng.permutation(len(self.train_tasks))[: self.cfg.episodes_per_iter].tolist())
            self.buffer.extend(self.teacher_seq(i) for i in ids)
            if it > 0:  # the first iteration is pure teacher forcing
                self.buffer.extend(self.student_seqs(ids))
            losses = self.train_steps(self.cfg.steps_per_iter, bar=self.cfg.progress)
            val = self.validate()
            row = {"iteration": it, "loss_first": losses[0], "loss_last": float(np.mean(losses[-10:])),
                   "val": val, "seconds": time.perf_counter() - t0}
            self.history.append(row)
            if best.offer(val["sr_pct"], val["ne_m"]):
                save_checkpoint(self.out / "best.safetensors", self.model, None,
                                {"train_config": asdict(self.cfg), "iteration": it, "history": self.history})
            if log is not None:
                log(f"{self.cfg.kind} iter {it}: loss {row['loss_first']:.4f} -> {row['loss_last']:.4f}, "
                    f"{self.cfg.val_split} SR {val['sr_pct']:.1f}% NE {val['ne_m']:.1f} m, {row['seconds']:.0f} s")
        return {"best_sr_pct": best.sr_pct, "history": self.history, "best": str(self.out / "best.safetensors")}
