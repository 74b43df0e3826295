"""A scripted stand-in for the policy: fly to the first grounded landmark's centroid, then stop.

It is NOT HETT. It exists so the flight loop can be tested (and flown with `--policy scripted`) without a
trained checkpoint; it has the same `reset(instruction, landmarks, frame=...)` / `step(observation, pose)`
interface and returns the same `hett_uav.policy.decision.Decision` (a torch-free module).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from hett_uav.policy.decision import Decision

NAME = "scripted landmark-centroid policy (not HETT)"


def polygon_centroid(points: Sequence[Sequence[float]]) -> tuple[float, float]:
    area2 = cx = cy = 0.0
    pts = [(float(p[0]), float(p[1])) for p in points]
    for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1], strict=True):
        c = x0 * y1 - x1 * y0
        area2 += c
        cx += (x0 + x1) * c
        cy += (y0 + y1) * c
    if abs(area2) < 1e-9:
        return sum(p[0] for p in pts) / len(pts), sum(p[1] for p in pts) / len(pts)
    return cx / (3 * area2), cy / (3 * area2)


class ScriptedPolicy:
    """Coarse steps of at most `max_step_m` towards the goal; stop within `arrive_m` or after `max_steps`."""

    name = NAME

    def __init__(self, max_step_m: float = 50.0, arrive_m: float = 5.0, max_steps: int = 20,
                 goal_xy_map: tuple[float, float] | None = None):
        self.max_step_m, self.arrive_m, self.max_steps = max_step_m, arrive_m, max_steps
        self._fixed_goal = goal_xy_map
        self.goal: tuple[float, float] | None = None
        self.calls = 0
        self._frame = None

    def reset(self, instruction: str, landmarks: Sequence[Sequence[Sequence[float]]], *, frame: Any = None) -> None:
        if self._fixed_goal is not None:
            self.goal = self._fixed_goal
        elif landmarks:
            self.goal = polygon_centroid(landmarks[0])
        else:
            raise ValueError("the scripted policy needs at least one landmark polygon")
        self._frame = frame
        self.calls = 0

    def _unit(self, x: float, y: float) -> tuple[float, float]:
        if self._frame is None:
            return (math.nan, math.nan)
        return ((x - self._frame.x_min) / 410.0, (self._frame.y_max - y) / 410.0)

    def step(self, observation: Any, pose: Sequence[float]) -> Decision:
        if self.goal is None:
            raise RuntimeError("step called before reset")
        x, y, z, yaw = (float(v) for v in pose)
        gx, gy = self.goal
        dist = math.hypot(gx - x, gy - y)
        progress = max(0.0, min(1.0, 1.0 - dist / 100.0))
        i = self.calls
        self.calls += 1
        common = dict(goal_xy_map=(gx, gy), goal_unit=self._unit(gx, gy), target_z=z, progress=progress, step_index=i)
        if dist <= self.arrive_m or i >= self.max_steps:
            return Decision("stop", target_xy_map=(x, y), target_yaw_rad=yaw, turn_rad=0.0, stop=True,
                                    reason="progress" if dist <= self.arrive_m else "max_steps", **common)
        bearing = math.atan2(gy - y, gx - x)
        step = min(self.max_step_m, dist)
        stage = "coarse" if dist > self.max_step_m else "fine"
        turn = math.atan2(math.sin(bearing - yaw), math.cos(bearing - yaw))
        return Decision(stage, target_xy_map=(x + step * math.cos(bearing), y + step * math.sin(bearing)),
                                target_yaw_rad=bearing, turn_rad=turn, stop=False, reason="", **common)
