"""CityNav's six discrete actions, the lookahead teacher over them, and the labels HETT trains on.

The teacher follows a reference path (see `episodes.reference_path`) the way the released CityNav code
generates its episodes: stop when the path's end is within 5 m (3-D), else climb / descend when the next
path point is more than 1 m above / below, else turn when it is more than 30 deg off the heading, else
fly forward 5 m. The "next point" is `lookahead` points past the nearest path point not behind the agent
(the path is never looked back on: the nearest point only moves forward).

Poses are `(x, y, z, yaw_rad)` in xy_map (z absolute, yaw CCW from east, wrapped to (-pi, pi]).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from hett_uav.citynav.geo import Pose, wrap_pi
from hett_uav.citynav.navmap import NavFrame

FORWARD_M = 5.0
TURN_RAD = math.pi / 6.0
VERTICAL_M = 2.0

STOP_DISTANCE_M = 5.0
TURN_THRESHOLD_RAD = math.pi / 6.0
VERTICAL_THRESHOLD_M = 1.0
LOOKAHEAD = 1
#: Beyond this many actions the teacher gives up (episodes with more than 500 are dropped anyway).
MAX_TEACHER_ACTIONS = 5000

PROGRESS_RANGE_M = 100.0
GRID_CELLS = 5


class Action(IntEnum):
    """The CityNav discrete actions, in the official order."""

    STOP = 0
    FORWARD = 1
    TURN_RIGHT = 2
    TURN_LEFT = 3
    UP = 4
    DOWN = 5


#: action -> (forward_m, dyaw_rad, dz_m); TURN_RIGHT is clockwise, i.e. a negative yaw change.
ACTION_DELTAS: dict[Action, tuple[float, float, float]] = {
    Action.STOP: (0.0, 0.0, 0.0),
    Action.FORWARD: (FORWARD_M, 0.0, 0.0),
    Action.TURN_RIGHT: (0.0, -TURN_RAD, 0.0),
    Action.TURN_LEFT: (0.0, TURN_RAD, 0.0),
    Action.UP: (0.0, 0.0, VERTICAL_M),
    Action.DOWN: (0.0, 0.0, -VERTICAL_M),
}


def to_action(action: int) -> Action:
    """An int (or Action) -> Action; ValueError naming the bad value otherwise."""
    try:
        return Action(int(action))
    except (ValueError, TypeError):
        raise ValueError(f"unknown action {action!r}; expected 0..5 ({', '.join(a.name for a in Action)})") from None


def move(pose: Pose, forward_m: float, dyaw_rad: float, dz_m: float) -> Pose:
    """Turn by dyaw_rad first, then move forward_m along the new yaw and dz_m vertically (no collisions)."""
    x, y, z, yaw = pose
    yaw2 = yaw if dyaw_rad == 0.0 and -math.pi < yaw <= math.pi else wrap_pi(yaw + dyaw_rad)
    return (x + forward_m * math.cos(yaw2), y + forward_m * math.sin(yaw2), z + dz_m, yaw2)


def apply_action(pose: Pose, action: int) -> Pose:
    """The pose after one discrete action: yaw' = wrap(yaw + dyaw), then a move along the new yaw."""
    return move(pose, *ACTION_DELTAS[to_action(action)])


def _as_path(path) -> np.ndarray:
    arr = np.asarray(path, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise ValueError(f"a reference path is a non-empty list of (x, y, z) points, got shape {arr.shape}")
    return arr


def teacher_action(pose: Pose, path, index: int = 0, lookahead: int = LOOKAHEAD) -> tuple[Action, int]:
    """The teacher's action at `pose`, and the new path index (the nearest point from `index` on).

    Pass the returned index back on the next call: it keeps the teacher from looking back along a path
    that crosses itself.
    """
    pts = _as_path(path)
    xyz = np.array(pose[:3], dtype=np.float64)
    if not 0 <= index < len(pts):
        raise ValueError(f"path index {index} outside 0..{len(pts) - 1}")
    if np.linalg.norm(pts[-1] - xyz) < STOP_DISTANCE_M:
        return Action.STOP, index
    nearest = index + int(np.argmin(np.linalg.norm(pts[index:] - xyz, axis=1)))
    nxt = pts[min(nearest + lookahead, len(pts) - 1)]
    dx, dy, dz = nxt - xyz
    if dz > VERTICAL_THRESHOLD_M:
        return Action.UP, nearest
    if dz < -VERTICAL_THRESHOLD_M:
        return Action.DOWN, nearest
    dyaw = 0.0 if math.hypot(dx, dy) < 0.01 else wrap_pi(math.atan2(dy, dx) - pose[3])
    if dyaw > TURN_THRESHOLD_RAD:
        return Action.TURN_LEFT, nearest
    if dyaw < -TURN_THRESHOLD_RAD:
        return Action.TURN_RIGHT, nearest
    return Action.FORWARD, nearest


def teacher_rollout(start_pose: Pose, path, lookahead: int = LOOKAHEAD,
                    max_actions: int = MAX_TEACHER_ACTIONS) -> tuple[list[int], list[Pose]]:
    """Roll the teacher out from start_pose: (actions ending in STOP, poses from the start on).

    If the teacher has not stopped after `max_actions` moves, the rollout ends there: the action list is
    then `max_actions + 1` long and does not end in STOP (callers drop such episodes).
    """
    pts = _as_path(path)
    pose = tuple(float(v) for v in start_pose)
    if len(pose) != 4:
        raise ValueError(f"a start pose is (x, y, z, yaw_rad), got {start_pose!r}")
    actions: list[int] = []
    poses: list[Pose] = [pose]
    index = 0
    while True:
        action, index = teacher_action(pose, pts, index, lookahead)
        actions.append(int(action))
        if action == Action.STOP or len(actions) > max_actions:
            return actions, poses
        pose = apply_action(pose, action)
        poses.append(pose)


def teacher_actions(start_pose: Pose, path, lookahead: int = LOOKAHEAD,
                    max_actions: int = MAX_TEACHER_ACTIONS) -> list[int]:
    """The teacher's actions from start_pose along path (ending in STOP; see teacher_rollout)."""
    return teacher_rollout(start_pose, path, lookahead, max_actions)[0]


# -- continuous-policy labels (HETT) ------------------------------------------------------------------

def progress_label(pose_xy: Sequence[float], goal_xy: Sequence[float], range_m: float = PROGRESS_RANGE_M) -> float:
    """clip(1 - dist_xy / 100 m, 0, 1): 1 at the goal, 0 from 100 m away."""
    d = math.hypot(goal_xy[0] - pose_xy[0], goal_xy[1] - pose_xy[1])
    return min(max(1.0 - d / range_m, 0.0), 1.0)


def relative_heading_rad(pose: Pose, goal_xy: Sequence[float]) -> float:
    """Angle from the agent's heading to the goal, CCW positive (goal on the left), in (-pi, pi]."""
    dx, dy = goal_xy[0] - pose[0], goal_xy[1] - pose[1]
    if math.hypot(dx, dy) < 1e-9:
        return 0.0
    return wrap_pi(math.atan2(dy, dx) - pose[3])


def relative_heading_sincos(pose: Pose, goal_xy: Sequence[float]) -> tuple[float, float]:
    """(sin, cos) of relative_heading_rad: the form HETT regresses."""
    a = relative_heading_rad(pose, goal_xy)
    return (math.sin(a), math.cos(a))


def grid_cell(goal_uv: Sequence[float], cells: int = GRID_CELLS) -> int:
    """Index (row-major, row 0 at the top/north) of the cells x cells grid cell holding a normalised goal."""
    if cells < 1:
        raise ValueError(f"grid needs at least one cell per side, got {cells}")
    col = min(max(int(math.floor(goal_uv[0] * cells)), 0), cells - 1)
    row = min(max(int(math.floor(goal_uv[1] * cells)), 0), cells - 1)
    return row * cells + col


@dataclass(frozen=True)
class HettLabels:
    """The supervision of one step: progress, relative heading (sin, cos), normalised goal, goal cell."""

    progress: float
    heading_sin: float
    heading_cos: float
    goal_u: float
    goal_v: float
    goal_cell: int


def hett_labels(pose: Pose, goal_xy: Sequence[float], frame: NavFrame, cells: int = GRID_CELLS) -> HettLabels:
    """All HETT labels of a pose for a goal; the goal is normalised in the map's 410 m frame (u east, v south)."""
    s, c = relative_heading_sincos(pose, goal_xy)
    u, v = frame.xy_to_unit(goal_xy[0], goal_xy[1])
    u, v = float(u), float(v)
    return HettLabels(progress_label(pose[:2], goal_xy), s, c, u, v, grid_cell((u, v), cells))
