"""A training-free rule agent: fly to the named landmark, find the described colour in the view, fly
there.

    policy = RulePolicy()
    policy.reset(instruction, landmarks, frame=NavFrame(x_min, y_max, ground_level_m))
    d = policy.step(observation, (x, y, z, yaw_rad))      # a `Decision`, as HETT's `Policy` returns

It is the bar a learned view path must beat (issue 10). What it uses is what the onboard agent has:
the instruction, the landmark polygons the landmark database matched, the map frame's ground level,
the pose and the camera frame (RGB + depth). Nothing is trained.

* Parse: the target's kind and colour from the instruction (`parse_target`): "<colour>
  <car|van|SUV|...>" for a car, "<colour> [<type>] roof" / "roof is <colour>" for a building; other
  targets have no cue.
* Coarse: fly (<= 50 m a step, facing the direction of travel) to the look point: the first
  landmark's centroid, moved past the landmark's edge by `compass_offset_m` when the text gives a
  compass relation ("north-east of X"). This stands in for HETT's coarse stage (its first goal
  guess).
* Detect (`detect`): pixels within `car_rgb_tol` (28) RGB units of the described car colour whose
  height above ground is 0.8-2.8 m, or (roofs, shaded by their pitch) of the same chromaticity and
  0.6-1.35 x its brightness higher than 3 m; height above ground = (z - ground level) - depth.
  Box-filtered into blobs.
* Fine: fly to the blob maximising score x a Gaussian prior (sigma `prior_sigma_m` = 25 m) around
  the view centre (in steps of <= 50 m, looking again after each); look once more from above it and
  re-centre on the blob nearest the centre (if within
  `recentre_max_m`); stop. No blob (or no cue): stop at the look point.

`RuleAgent(detector=ViewPathDetector(net))` (`hett-uav eval --agent viewpath --checkpoint VP`) runs
the same rule with a trained view path's heatmap as the detector. The colour prototypes are the
built-in city's palettes (`citynav.synth.plan`): on real CityNav imagery they would have to be
calibrated. Episodes end by the rule's stop (reason "stop") or `max_steps`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from hett_uav.citynav.geo import wrap_pi
from hett_uav.citynav.navmap import NavFrame, Polygon
from hett_uav.policy.cue import TargetCue, car_palette, parse_target, roof_palette  # noqa: F401 (re-exported)
from hett_uav.policy.decision import Decision
from hett_uav.policy.history import HEATMAP_MIN_SCORE, GroundingMemory, map_to_view, view_to_map

NAME = "rule (colour + height detector, training-free)"
COMPASS_DEG = {
    "east": 0,
    "north-east": 45,
    "north": 90,
    "north-west": 135,
    "west": 180,
    "south-west": 225,
    "south": 270,
    "south-east": 315,
}


def height_above_ground(depth_m: np.ndarray, alt_agl_m: float, size: int) -> np.ndarray:
    """(size, size) metres above the ground level: alt_agl - depth, 0 where the depth is unknown
    (0)."""
    d = cv2.resize(np.asarray(depth_m, np.float32), (size, size), interpolation=cv2.INTER_NEAREST)
    return np.where(d > 0, np.float32(alt_agl_m) - d, np.float32(0.0))


def detect(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    alt_agl_m: float,
    cue: TargetCue,
    car_rgb_tol: float = 28.0,
) -> np.ndarray | None:
    """Blob score in [0, 1] per RGB pixel for the cue, None when the cue has no colour."""
    if cue.kind is None or cue.rgb is None:
        return None
    x = np.asarray(rgb, np.float32)
    hgt = height_above_ground(depth_m, alt_agl_m, x.shape[0])
    proto = np.asarray(cue.rgb, np.float32)
    if cue.kind == "Car":
        m = (np.linalg.norm(x - proto, axis=-1) < car_rgb_tol) & (hgt > 0.8) & (hgt < 2.8)
        k = 7
    else:
        chrom = np.linalg.norm(
            x / (x.sum(-1, keepdims=True) + 1.0) - proto / (proto.sum() + 1.0), axis=-1
        )
        bright = x.mean(-1) / max(float(proto.mean()), 1.0)
        m = (chrom < 0.03) & (bright > 0.6) & (bright < 1.35) & (hgt > 3.0)
        k = 15
    return cv2.boxFilter(m.astype(np.float32), -1, (k, k))


def pixel_offsets_m(size: int, half_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(forward_m, left_m) of every pixel centre of a nadir view of half-side half_m (image top =
    forward)."""
    s = 2.0 * half_m / size
    c = half_m - (np.arange(size, dtype=np.float32) + 0.5) * s
    return np.repeat(c[:, None], size, 1), np.repeat(c[None, :], size, 0)


def pick_blob(
    score: np.ndarray | None, half_m: float, prior_sigma_m: float
) -> tuple[float, float] | None:
    """(forward_m, left_m) of the best blob under a Gaussian prior around the view centre, or
    None."""
    if score is None or float(score.max()) <= 0.0:
        return None
    fwd, left = pixel_offsets_m(score.shape[0], half_m)
    w = score * np.exp(-0.5 * (fwd**2 + left**2) / prior_sigma_m**2)
    i = np.unravel_index(int(np.argmax(w)), w.shape)
    if w[i] <= 0.0:
        return None
    return float(fwd[i]), float(left[i])


def polygon_centroid(poly: Polygon) -> tuple[float, float]:
    """Area centroid of a simple polygon (the vertex mean when it is degenerate)."""
    p = np.asarray(poly, np.float64)
    x, y = p[:, 0], p[:, 1]
    xs, ys = np.roll(x, -1), np.roll(y, -1)
    cross = x * ys - xs * y
    a = cross.sum() / 2.0
    if abs(a) < 1e-9:
        return float(x.mean()), float(y.mean())
    return float(((x + xs) * cross).sum() / (6 * a)), float(((y + ys) * cross).sum() / (6 * a))


def look_point(
    instruction: str, landmarks: Sequence[Polygon], offset_m: float
) -> tuple[float, float] | None:
    """Where to look first: the first landmark's centroid, moved past its edge along a compass
    relation."""
    if not landmarks:
        return None
    cx, cy = polygon_centroid(landmarks[0])
    text = instruction.lower()
    m = re.search(
        r"\b(north-east|north-west|south-east|south-west|north|south|east|west) of\b", text
    )
    if m is None or offset_m <= 0:
        return cx, cy
    a = math.radians(COMPASS_DEG[m.group(1)])
    d = np.asarray(landmarks[0], np.float64) - (cx, cy)
    reach = max(0.0, float((d @ np.array([math.cos(a), math.sin(a)])).max()))
    return cx + (reach + offset_m) * math.cos(a), cy + (reach + offset_m) * math.sin(a)


@dataclass
class RuleConfig:
    coarse_max_step_m: float = 50.0
    arrive_m: float = (
        5.0  # as HETT's coarse_arrive_m: the vehicle reaches a setpoint within its accept radius
    )
    compass_offset_m: float = 25.0  # tuned on train_seen (15 / 25 / 35 m: SR 51 / 54 / 53 %)
    prior_sigma_m: float = 25.0
    recentre_sigma_m: float = 8.0
    recentre_max_m: float = 15.0
    car_rgb_tol: float = 28.0
    max_steps: int = 20
    memory: bool = False  # remember blobs seen on the way (policy.history); fall back to them at the look
    memory_min_score: float = 0.1  # a remembered blob's score (matching fraction of its box) to fly back to


class ColourDetector:
    """The rule's detector: `detect` with the instruction's parsed cue."""

    memory_min_score = 0.3  # HETT's grounding memory: a box at least 30 % matching pixels

    def __init__(self, car_rgb_tol: float = 28.0):
        self.car_rgb_tol = car_rgb_tol

    def for_instruction(self, instruction: str):
        cue = parse_target(instruction)

        def score(observation, alt_agl_m: float) -> np.ndarray | None:
            return detect(observation.rgb, observation.depth_m, alt_agl_m, cue, self.car_rgb_tol)

        return cue, score


class ViewPathDetector:
    """A trained view path (`policy.viewpath`) in the detector's place: its heatmap (softmax over
    the view's cells) is the blob score, so the same look / fly / re-centre rule tests what it
    learned."""

    memory_min_score = HEATMAP_MIN_SCORE  # HETT's grounding memory reads the heatmap as HETT's own view path

    def __init__(self, net):
        self.net = net.eval()

    def for_instruction(self, instruction: str):
        import torch

        from hett_uav.policy.viewpath import view_input

        tokens = self.net.tokenize([instruction])
        g = self.net.config.grid

        def score(observation, alt_agl_m: float) -> np.ndarray:
            v = view_input(
                observation.rgb, observation.depth_m, alt_agl_m, self.net.config.image_px
            )
            with torch.no_grad():
                logits = self.net(torch.from_numpy(v).permute(2, 0, 1)[None], tokens)
            return logits.softmax(-1).view(g, g).numpy()

        return TargetCue("heatmap", None), score


class RulePolicy:
    """One episode at a time, with HETT `Policy`'s interface (reset / step -> Decision)."""

    name = "rule"

    def __init__(self, config: RuleConfig | None = None, detector=None):
        self.config = config or RuleConfig()
        self.detector = detector or ColourDetector(self.config.car_rgb_tol)
        self._frame: NavFrame | None = None

    def reset(self, instruction: str, landmarks: Sequence[Polygon], *, frame: NavFrame) -> None:
        self._frame = frame
        self.cue, self._score = self.detector.for_instruction(instruction)
        self._look = look_point(instruction, landmarks, self.config.compass_offset_m)
        self._phase = "coarse"
        self._calls = 0
        self._moves = 0
        self._goal: tuple[float, float] | None = self._look
        self.memory = GroundingMemory(peaks_per_view=5, rel_peak_score=0.0) if self.config.memory else None

    def step(self, observation: Any, pose: Sequence[float]) -> Decision:
        if self._frame is None:
            raise RuntimeError("RulePolicy.step called before reset")
        x, y, z, _ = (float(v) for v in pose)
        cfg = self.config
        if self._goal is None:  # no landmark matched: nowhere to go
            return self._stop(pose, "stop")
        if self._phase == "done":
            return self._stop(pose, "stop")
        if self._moves >= cfg.max_steps:
            return self._stop(pose, "max_steps")
        half_m = max(z - self._frame.ground_level_m, 1.0)
        score = None
        if self.memory is not None:
            score = self._score(observation, half_m)
            self.memory.observe(score, pose, half_m, step=self._calls)
        if self._phase == "coarse":
            gx, gy = self._look
            dist = math.hypot(gx - x, gy - y)
            if dist > cfg.arrive_m:
                step = min(cfg.coarse_max_step_m, dist)
                b = math.atan2(gy - y, gx - x)
                return self._move(
                    "coarse", x + step * math.cos(b), y + step * math.sin(b), z, wrap_pi(b)
                )
            self._phase = "look"
        if score is None:
            score = self._score(observation, half_m)
        if self._phase == "look":
            blob = pick_blob(score, half_m, cfg.prior_sigma_m)
            if blob is None and self.memory is not None:
                blob = self._remembered_blob(pose)
            if blob is None:
                return self._stop(pose, "stop")
            dist = math.hypot(*blob)
            if dist > cfg.coarse_max_step_m:  # one capped step towards it, then look again
                k = cfg.coarse_max_step_m / dist
                return self._move_to_blob(pose, (blob[0] * k, blob[1] * k))
            self._phase = "recentre"
            return self._move_to_blob(pose, blob)
        blob = pick_blob(score, half_m, cfg.recentre_sigma_m)
        self._phase = "done"
        if (
            blob is None
            or math.hypot(*blob) > cfg.recentre_max_m
            or math.hypot(*blob) < cfg.arrive_m
        ):
            return self._stop(pose, "stop")
        return self._move_to_blob(pose, blob)

    def _remembered_blob(self, pose) -> tuple[float, float] | None:
        """(forward_m, left_m) of the blob seen earlier that is strongest under the prior around the look
        point, when the current view has none."""
        c = self.memory.best(self.config.memory_min_score, near_xy=self._look, sigma_m=self.config.prior_sigma_m)
        return None if c is None else map_to_view(pose, *c.xy_map)

    def _move_to_blob(self, pose, blob: tuple[float, float]) -> Decision:
        z, yaw = float(pose[2]), float(pose[3])
        fwd_m, left_m = blob
        bx, by = view_to_map(pose, fwd_m, left_m)
        self._goal = (bx, by)
        return self._move("fine", bx, by, z, yaw, turn_rad=math.atan2(left_m, fwd_m))

    def _move(
        self, stage: str, tx: float, ty: float, z: float, yaw: float, turn_rad: float = 0.0
    ) -> Decision:
        d = self._decision(stage, (tx, ty), z, yaw, turn_rad, False, "")
        self._moves += 1
        return d

    def _stop(self, pose, reason: str) -> Decision:
        x, y, z, yaw = (float(v) for v in pose)
        self._phase = "done"
        return self._decision("stop", (x, y), z, yaw, 0.0, True, reason)

    def _decision(self, stage, target_xy, z, yaw, turn_rad, stop, reason) -> Decision:
        goal = self._goal if self._goal is not None else target_xy
        d = Decision(
            stage=stage,
            goal_xy_map=goal,
            goal_unit=self._frame.xy_to_unit(*goal),
            target_xy_map=target_xy,
            target_z=z,
            target_yaw_rad=yaw,
            turn_rad=turn_rad,
            progress=1.0 if stop else 0.0,
            stop=stop,
            reason=reason,
            step_index=self._calls,
        )
        self._calls += 1
        return d


class RuleAgent:
    """The rule row of the evaluation tables: one `RulePolicy` per episode of the batch."""

    needs_observation = True

    def __init__(self, config: RuleConfig | None = None, detector=None, name: str = "rule"):
        self.config = config or RuleConfig()
        self.detector = detector
        self.name = name
        self.max_calls = self.config.max_steps + 1
        self._policies: list[RulePolicy] = []
        self._done: list[Any] = []

    def reset(self, tasks) -> None:
        self._policies = []
        for t in tasks:
            p = RulePolicy(self.config, self.detector)
            p.reset(t.instruction, t.landmarks, frame=t.frame)
            self._policies.append(p)
        self._done = [None] * len(tasks)

    def act(self, observations, poses):
        from hett_uav.citynav.tasks import Step

        out = []
        for i, (p, obs, pose) in enumerate(zip(self._policies, observations, poses, strict=True)):
            if self._done[i] is not None:
                out.append(self._done[i])
                continue
            d = p.step(obs, pose)
            info = {
                "stage": d.stage,
                "goal_xy_map": [round(v, 3) for v in d.goal_xy_map],
                "cue": f"{p.cue.colour} {p.cue.kind}" if p.cue.kind else "none",
            }
            if d.stage == "fine":
                info["turn_rad"] = round(d.turn_rad, 5)
            if d.stop:
                info["reason"] = d.reason
            st = Step(
                (d.target_xy_map[0], d.target_xy_map[1], d.target_z, d.target_yaw_rad), d.stop, info
            )
            if d.stop:
                self._done[i] = st
            out.append(st)
        return out
