"""The decision a navigation policy returns each step: shared by HETT's `Policy`, the baselines' rollouts and
the onboard agent's scripted stand-in. Kept free of torch so the agent can use it without loading a network."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Decision:
    """One step's decision. Angles follow the yaw convention (CCW from +x east, rad).

    stage:          "coarse", "fine" or "stop" (the stage that produced it)
    goal_xy_map:    the predicted target g_t in map xy (metres); goal_unit the same as (u, v) in [0,1]^2
    target_xy_map, target_z, target_yaw_rad: the commanded move (the current pose when stopping)
    turn_rad:       a_t, the predicted turn relative to the current yaw (CCW positive)
    progress:       r_t in [0, 1]
    stop:           True when the episode ends here; reason "progress" or "max_steps" ("" otherwise)
    step_index:     0-based index of this decision in the episode
    goal_source:    where goal_xy_map came from: "model" (the network's g_t), "memory" (a candidate the
                    grounding memory kept, `policy.history`)
    """

    stage: str
    goal_xy_map: tuple[float, float]
    goal_unit: tuple[float, float]
    target_xy_map: tuple[float, float]
    target_z: float
    target_yaw_rad: float
    turn_rad: float
    progress: float
    stop: bool
    reason: str
    step_index: int
    goal_source: str = "model"
