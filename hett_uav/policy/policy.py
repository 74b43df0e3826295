"""The two-stage HETT policy: the object evaluation and the onboard agent both drive, unchanged.

    policy = load_policy("runs/hett/best.safetensors")  # hett_uav.policy.checkpoint
    policy.reset(instruction, landmarks, frame=NavFrame(x_min, y_max, ground_level_m))
    while True:
        d = policy.step(observation, (x, y, z, yaw_rad))      # observation.rgb, observation.depth_m
        if d.stop:
            break
        fly to (d.target_xy_map, d.target_z), facing d.target_yaw_rad

Control rule (PolicyConfig):
* coarse stage: fly straight towards the predicted goal g_t (map xy via the 410 m frame), at most
  `coarse_max_step_m` (50 m) per step, facing the direction of travel, at constant altitude;
* once the agent is within `coarse_arrive_m` (5 m) of the predicted goal the fine stage takes over for
  the rest of the episode. `fine_mode="turn_move"` (default, issue 4): turn by a_t and move
  `fine_step_m` (5 m) along the new yaw. `fine_mode="released"` (the released code): move 5 m forward
  if |a_t| < 15 deg, else only rotate by a_t. `fine_turn="heatmap"` (a diagnostic ablation of the fine
  stage's transformer, models with a view path only) takes a_t from the view path's heatmap instead: the
  turn towards its peak cell (`ViewPathFeatures.summary`), the same token the transformer reads;
* stop, in either stage, when r_t > `stop_threshold` (tune it on validation), or when `max_steps` (20)
  moves have been made: the call after the 20th move returns a stop without running the network.
* grounding memory (`memory`, off by default; `hett_uav.policy.history`): every view's grounding map (the
  view path's heatmap or the view attention for "model", a given detector for "detector") is merged into
  candidate target positions in xy_map with scores; the goal moves from g_t to the strongest candidate
  within `memory_radius_m` (50 m) of g_t (scores weighted by a `memory_sigma_m` 25 m prior around g_t)
  that reaches the source's minimum score, and the fine stage flies back to it (coarse) once it is
  farther than `memory_return_m` (10 m): a target seen earlier is returned to after it left the view;
* a model built with `two_stage=False` (the ablation) is one stage: every step flies towards g_t
  (re-predicted from all tokens, the view included) by the coarse rule, and the episode stops once the
  agent is within `coarse_arrive_m` of g_t (reason "goal"): goal prediction without the refinement.

Everything runs in eval mode under `torch.inference_mode`; no sampling, so decisions are deterministic.
`PolicyBatch` runs many episodes in one network call per step and gives the same decisions.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from hett_uav.citynav.geo import wrap_pi
from hett_uav.citynav.navmap import ALT_SCALE_M, NavFrame, Polygon
from hett_uav.errors import HettError
from hett_uav.io import config_from_dict
from hett_uav.policy.decision import Decision
from hett_uav.policy.history import (
    MEMORY_SOURCES,
    GroundingMemory,
    GroundingMemoryError,
    make_grounding,
    view_attention_map,
)
from hett_uav.policy.model import HettModel, preprocess_view

RGB_SHAPE = (224, 224, 3)
DEPTH_SHAPE = (256, 256)


class PolicyInputError(HettError):
    """An observation, pose, instruction or call order the policy cannot accept."""


FINE_TURNS = ("model", "heatmap")


@dataclass
class PolicyConfig:
    """Control-rule parameters (saved in checkpoints beside the network config)."""

    coarse_max_step_m: float = 50.0
    coarse_arrive_m: float = 5.0
    fine_step_m: float = 5.0
    fine_mode: str = "turn_move"  # "turn_move" or "released"
    fine_turn: str = "model"  # "model" (the heading readout a_t) or "heatmap" (the turn to the heatmap's peak)
    released_turn_min_rad: float = math.radians(15.0)
    stop_threshold: float = 0.9
    max_steps: int = 20
    memory: str = "off"  # grounding memory (policy.history): "off", "model" (view attention), "detector"
    memory_min_score: float | None = None  # a candidate's score to become the goal; None: the source's
    memory_return_m: float = 10.0  # the fine stage flies back to a remembered candidate farther than this
    memory_radius_m: float = 50.0  # only candidates this close to the network's goal g_t can become the goal
    memory_sigma_m: float = 25.0  # and among them a Gaussian prior around g_t weighs the scores (as the rule's)
    memory_switch_ratio: float = 1.5  # the goal leaves its candidate for one this many times its weight

    def __post_init__(self) -> None:
        if self.fine_mode not in ("turn_move", "released"):
            raise PolicyInputError(f"fine_mode must be 'turn_move' or 'released', got {self.fine_mode!r}")
        if self.fine_turn not in FINE_TURNS:
            raise PolicyInputError(f"fine_turn must be one of {', '.join(FINE_TURNS)}, got {self.fine_turn!r}")
        if not 0.0 <= self.stop_threshold <= 1.0:
            raise PolicyInputError(f"stop_threshold must be in [0, 1], got {self.stop_threshold}")
        if self.max_steps < 1 or self.coarse_max_step_m <= 0 or self.fine_step_m <= 0 or self.coarse_arrive_m < 0:
            raise PolicyInputError(f"bad PolicyConfig distances/limits: {self}")
        if self.memory not in MEMORY_SOURCES:
            raise PolicyInputError(f"memory must be one of {', '.join(MEMORY_SOURCES)}, got {self.memory!r}")
        if self.memory_switch_ratio < 1.0:
            raise PolicyInputError(f"memory_switch_ratio must be >= 1, got {self.memory_switch_ratio}")
        if min(self.memory_return_m, self.memory_radius_m, self.memory_sigma_m) <= 0:
            raise PolicyInputError(f"memory_return_m, memory_radius_m and memory_sigma_m must be positive, got "
                                   f"{self.memory_return_m}, {self.memory_radius_m}, {self.memory_sigma_m}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> PolicyConfig:
        return config_from_dict(cls, d, PolicyInputError, "policy config")


@dataclass
class _Episode:
    frame: NavFrame
    moves: int = 0
    calls: int = 0
    fine: bool = False
    done: Decision | None = None
    history_v: list[torch.Tensor] | None = None
    history_uv: list[tuple[float, float]] | None = None
    last: Decision | None = None
    memory: GroundingMemory | None = None
    score_fn: Any = None
    memory_goal: Any = None  # the candidate the goal moved to last


def _check_observation(obs: Any, i: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        rgb, depth = np.asarray(obs.rgb), np.asarray(obs.depth_m)
    except AttributeError as e:
        raise PolicyInputError(f"observation {i} must have .rgb and .depth_m arrays") from e
    if rgb.shape != RGB_SHAPE or rgb.dtype != np.uint8:
        raise PolicyInputError(f"observation {i}: rgb must be {RGB_SHAPE} uint8, got {rgb.shape} {rgb.dtype}")
    if depth.shape != DEPTH_SHAPE:
        raise PolicyInputError(f"observation {i}: depth_m must be {DEPTH_SHAPE}, got {depth.shape}")
    if not np.all(np.isfinite(depth)):
        raise PolicyInputError(f"observation {i}: depth_m has non-finite values")
    return rgb, depth.astype(np.float32, copy=False)


def _check_pose(pose: Any, i: int) -> tuple[float, float, float, float]:
    try:
        x, y, z, yaw = (float(v) for v in pose)
    except (TypeError, ValueError) as e:
        raise PolicyInputError(f"pose {i} must be (x, y, z, yaw_rad) in xy_map, got {pose!r}") from e
    if not all(math.isfinite(v) for v in (x, y, z, yaw)):
        raise PolicyInputError(f"pose {i} has non-finite values: {pose!r}")
    return x, y, z, yaw


@contextlib.contextmanager
def _eval_mode(model: torch.nn.Module):
    """Eval mode and no autograd for one call, restoring the caller's train/eval mode (DAgger rollouts)."""
    was_training = model.training
    if was_training:  # a walk over every submodule: only when there is a mode to change
        model.eval()
    try:
        with torch.inference_mode():
            yield
    finally:
        if was_training:
            model.train()


class PolicyBatch:
    """The two-stage policy over a batch of episodes, one network call per `step`.

    The model is shared, not copied: a trainer can roll out the student with the weights it is
    training; each call runs in eval mode and restores the model's mode afterwards.
    """

    def __init__(self, model: HettModel, config: PolicyConfig | None = None, device: str | torch.device = "cpu",
                 detector: Any = None, fuse_darknet: bool = False):
        """detector: the grounding memory's detector when `config.memory` is "detector"
        (`rule.ViewPathDetector` for a trained view path, `rule.ColourDetector`). fuse_darknet: run a
        snapshot of the Darknet (when the model has one) with its batch norms folded (`policy.inference`;
        evaluation of a fixed checkpoint only: later weight updates are not seen)."""
        self.model = model.to(device)
        self._darknet = None
        self.visual_hook: Any = None  # called with (O_t, view path logits or None) of every network step
        if fuse_darknet and model.darknet is not None:
            from hett_uav.policy.inference import fused_darknet

            self._darknet = fused_darknet(self.model.darknet)
        self.config = config or PolicyConfig()
        if self.config.fine_turn == "heatmap" and model.viewpath is None:
            raise PolicyInputError("fine_turn 'heatmap' needs a model with a view path (HettConfig view_path)")
        self.device = torch.device(device)
        try:
            self.grounding = make_grounding(self.config.memory, detector)
        except GroundingMemoryError as exc:
            raise PolicyInputError(str(exc)) from exc
        self._episodes: list[_Episode] = []

    def __len__(self) -> int:
        return len(self._episodes)

    def reset(self, instructions: Sequence[str], landmarks: Sequence[Sequence[Polygon]],
              frames: Sequence[NavFrame]) -> None:
        """Start one episode per instruction: encode it and its landmark map (cached for the episode)."""
        if not (len(instructions) == len(landmarks) == len(frames)) or not instructions:
            raise PolicyInputError(
                f"reset needs equally many (>= 1) instructions, landmark lists and frames, got "
                f"{len(instructions)}, {len(landmarks)}, {len(frames)}"
            )
        for i, fr in enumerate(frames):
            if not isinstance(fr, NavFrame):
                raise PolicyInputError(f"frame {i} must be a NavFrame, got {type(fr).__name__}")
        cfg = self.model.config
        maps = np.stack([fr.landmark_map(lm, cfg.landmark_px) for fr, lm in zip(frames, landmarks, strict=True)])
        with _eval_mode(self.model):
            tokens = {k: v.to(self.device) for k, v in self.model.tokenize(list(instructions)).items()}
            self._e, self._e_mask = self.model.encode_instruction(tokens)  # (B, N, D), (B, N)
            self._vp_tokens = {k: v for k, v in tokens.items() if k.startswith("vp_")}  # view path's, if on
            self._l = self.model.encode_landmarks(torch.from_numpy(maps).unsqueeze(1).to(self.device))  # (B, D)
        self._episodes = [_Episode(fr, history_v=[], history_uv=[]) for fr in frames]
        if self.grounding is not None:
            for ep, text in zip(self._episodes, instructions, strict=True):
                ep.memory = GroundingMemory()
                if not self.grounding.needs_network:
                    ep.score_fn = self.grounding.for_instruction(text)

    def step(self, observations: Sequence[Any], poses: Sequence[Sequence[float]]) -> list[Decision]:
        """Decide for every episode. Episodes that already stopped return their stop decision again
        (their observation is not read and may be None)."""
        if not self._episodes:
            raise PolicyInputError("step called before reset")
        if len(observations) != len(self._episodes) or len(poses) != len(self._episodes):
            raise PolicyInputError(
                f"step needs {len(self._episodes)} observations and poses, got {len(observations)} and {len(poses)}"
            )
        out: list[Decision | None] = [None] * len(self._episodes)
        run, rgbs, depths, pose_list, obs_list = [], [], [], [], []
        for i, ep in enumerate(self._episodes):
            if ep.done is not None:
                out[i] = ep.done
                continue
            pose = _check_pose(poses[i], i)
            if ep.moves >= self.config.max_steps:
                out[i] = ep.done = self._stop(ep, pose, ep.last, "max_steps")
                continue
            rgb, depth = _check_observation(observations[i], i)
            run.append(i)
            rgbs.append(rgb)
            depths.append(depth)
            pose_list.append(pose)
            obs_list.append(observations[i])
        if run:
            with _eval_mode(self.model):
                decisions = self._network_step(run, rgbs, depths, pose_list, obs_list)
            for i, dec in zip(run, decisions, strict=True):
                out[i] = dec
        return out  # type: ignore[return-value]

    def _network_step(self, run, rgbs, depths, poses, observations) -> list[Decision]:
        model, dev = self.model, self.device
        idx = torch.tensor(run, device=dev)
        e, e_mask, lmk = self._e[idx], self._e_mask[idx], self._l[idx]
        view = preprocess_view(torch.from_numpy(np.stack(rgbs)).to(dev), torch.from_numpy(np.stack(depths)).to(dev))
        feats = np.stack([self._episodes[i].frame.pose_features(*p) for i, p in zip(run, poses, strict=True)])
        pose_t = torch.from_numpy(feats).to(dev)  # (A, 5)
        vp_tokens = {k: t[idx] for k, t in self._vp_tokens.items()}
        o, vp_logits = model.encode_visual(view, pose_t[:, 2] * ALT_SCALE_M, vp_tokens, self._darknet)
        if self.visual_hook is not None:
            self.visual_hook(o, vp_logits)
        v = model.encode_view(None, e, e_mask, features=o)  # (A, D)
        p = model.encode_pose(pose_t)  # (A, D)
        h = model.encode_heatmap_token(vp_logits) if vp_logits is not None else None
        if self.grounding is not None:
            self._remember(run, poses, observations, o, e, e_mask, vp_logits)
        for k, i in enumerate(run):
            ep = self._episodes[i]
            ep.history_v.append(v[k])
            ep.history_uv.append((float(feats[k, 0]), float(feats[k, 1])))
        t_max = max(len(self._episodes[i].history_v) for i in run)
        m = v.new_zeros(len(run), t_max, v.shape[1])
        uv = v.new_zeros(len(run), t_max, 2)
        m_mask = torch.zeros(len(run), t_max, dtype=torch.bool, device=dev)
        for k, i in enumerate(run):
            ep = self._episodes[i]
            n = len(ep.history_v)
            m[k, :n] = torch.stack(ep.history_v)
            uv[k, :n] = torch.tensor(ep.history_uv, dtype=uv.dtype, device=dev)
            m_mask[k, :n] = True
        f, f_mask = model.history_tokens(m, uv, m_mask, e, e_mask)
        pred = model.decide(e, e_mask, lmk, f, f_mask, v, p, h)
        goal = pred.goal.cpu().numpy().astype(np.float64)
        turn_rad = pred.turn_rad
        if self.config.fine_turn == "heatmap":
            turn_rad = model.heatmap_token.peak_turn_rad(vp_logits.float())
        turn = turn_rad.cpu().numpy().astype(np.float64)
        prog = pred.progress.cpu().numpy().astype(np.float64)
        return [self._control(self._episodes[i], poses[k], goal[k], float(turn[k]), float(prog[k]))
                for k, i in enumerate(run)]

    def _remember(self, run, poses, observations, o, e, e_mask, vp_logits) -> None:
        """Each running episode's grounding map of this view, merged into its memory (before deciding):
        memory "model" reads the view path's heatmap when the model has one, else its view attention."""
        heat = None
        if self.grounding.needs_network and vp_logits is not None:
            g = self.model.viewpath.config.grid
            heat = vp_logits.float().softmax(-1).view(-1, g, g).cpu().numpy()  # (A, G, G)
        elif self.grounding.needs_network:
            heat = view_attention_map(self.model.view_attn, o, e, e_mask).float().cpu().numpy()  # (A, h, w)
        for k, i in enumerate(run):
            ep = self._episodes[i]
            half_m = max(poses[k][2] - ep.frame.ground_level_m, 1.0)
            score = heat[k] if heat is not None else ep.score_fn(observations[k], half_m)
            ep.memory.observe(score, poses[k], half_m, step=ep.calls)

    def _memory_goal(self, ep: _Episode, goal_xy: tuple[float, float]):
        """The remembered candidate the coarse target moves to (near the network's goal), or None."""
        if ep.memory is None:
            return None
        cfg = self.config
        lo = cfg.memory_min_score
        if lo is None:
            lo = self.grounding.min_score_for(self.model)
        gate = dict(min_score=lo, near_xy=goal_xy, sigma_m=cfg.memory_sigma_m, radius_m=cfg.memory_radius_m)
        best = ep.memory.best(**gate)
        cur = ep.memory_goal
        if best is not None and cur is not None and best is not cur and cur in ep.memory.candidates:
            w_cur = ep.memory.weight(cur, **gate)
            if w_cur is not None and ep.memory.weight(best, **gate) < cfg.memory_switch_ratio * w_cur:
                best = cur  # hysteresis: another candidate must be clearly better to be flown to instead
        ep.memory_goal = best
        return best

    def _control(self, ep: _Episode, pose, goal_unit, turn_rad: float, progress: float) -> Decision:
        cfg = self.config
        x, y, z, yaw = pose
        gx, gy = ep.frame.unit_to_xy(float(goal_unit[0]), float(goal_unit[1]))
        goal_source = "model"
        cand = self._memory_goal(ep, (gx, gy))
        if cand is not None:
            gx, gy = cand.xy_map
            goal_unit = ep.frame.xy_to_unit(gx, gy)
            goal_source = "memory"
            if ep.fine and math.hypot(gx - x, gy - y) > cfg.memory_return_m:
                ep.fine = False  # the remembered target is behind: fly back to it
        common = dict(goal_xy_map=(gx, gy), goal_unit=(float(goal_unit[0]), float(goal_unit[1])),
                      target_z=z, turn_rad=turn_rad, progress=progress, step_index=ep.calls,
                      goal_source=goal_source)
        ep.calls += 1
        if progress > cfg.stop_threshold:
            ep.done = Decision(stage="stop", target_xy_map=(x, y), target_yaw_rad=yaw, stop=True,
                               reason="progress", **common)
            return ep.done
        dist = math.hypot(gx - x, gy - y)
        if not self.model.config.two_stage and dist <= cfg.coarse_arrive_m:
            ep.done = Decision(stage="stop", target_xy_map=(x, y), target_yaw_rad=yaw, stop=True,
                               reason="goal", **common)
            return ep.done
        if not ep.fine and self.model.config.two_stage and dist <= cfg.coarse_arrive_m:
            ep.fine = True
        if not ep.fine:
            step = min(cfg.coarse_max_step_m, dist)
            bearing = math.atan2(gy - y, gx - x)
            dec = Decision(stage="coarse", target_xy_map=(x + step * math.cos(bearing), y + step * math.sin(bearing)),
                           target_yaw_rad=wrap_pi(bearing), stop=False, reason="", **common)
        else:
            if cfg.fine_mode == "turn_move" or abs(turn_rad) >= cfg.released_turn_min_rad:
                new_yaw = wrap_pi(yaw + turn_rad)
            else:
                new_yaw = wrap_pi(yaw)
            move = cfg.fine_step_m
            if cfg.fine_mode == "released" and abs(turn_rad) >= cfg.released_turn_min_rad:
                move = 0.0
            dec = Decision(stage="fine", target_xy_map=(x + move * math.cos(new_yaw), y + move * math.sin(new_yaw)),
                           target_yaw_rad=new_yaw, stop=False, reason="", **common)
        ep.moves += 1
        ep.last = dec
        return dec

    def _stop(self, ep: _Episode, pose, last: Decision | None, reason: str) -> Decision:
        x, y, z, yaw = pose
        goal = last.goal_xy_map if last else (x, y)
        goal_unit = last.goal_unit if last else ep.frame.xy_to_unit(x, y)
        dec = Decision(stage="stop", goal_xy_map=goal, goal_unit=goal_unit, target_xy_map=(x, y), target_z=z,
                       target_yaw_rad=yaw, turn_rad=last.turn_rad if last else 0.0,
                       progress=last.progress if last else 0.0, stop=True, reason=reason, step_index=ep.calls,
                       goal_source=last.goal_source if last else "model")
        ep.calls += 1
        return dec


class Policy:
    """One episode at a time: `reset(instruction, landmarks, frame=...)`, `step(observation, pose)`."""

    def __init__(self, model: HettModel, config: PolicyConfig | None = None, device: str | torch.device = "cpu",
                 detector: Any = None):
        self._batch = PolicyBatch(model, config, device, detector)

    @property
    def model(self) -> HettModel:
        return self._batch.model

    @property
    def config(self) -> PolicyConfig:
        return self._batch.config

    def reset(self, instruction: str, landmarks: Sequence[Polygon], *, frame: NavFrame) -> None:
        """Start an episode. landmarks: polygons in xy_map, each a list of (x, y); frame: the map's anchor."""
        self._batch.reset([instruction], [landmarks], [frame])

    def step(self, observation: Any, pose: Sequence[float]) -> Decision:
        """Decide from an observation (rgb (224,224,3) uint8, depth_m (256,256)) and pose (x, y, z, yaw_rad)."""
        return self._batch.step([observation], [pose])[0]
