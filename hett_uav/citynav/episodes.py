"""Episode generation as the released CityNav code does it: the reference path, teacher actions, filters.

The reference path starts at the start pose and walks the human trajectory, then the final marker, in
straight 5 m strides, keeping a point only when it is more than 5 m from the last kept one (so the final
marker itself is dropped when it lies within 5 m of the last kept point, as in the released code).
The released strides are 5 m * d / (d + 0.01), a hair under 5 m, so on a straight leg every other stride
point is kept and kept points sit about 10 m apart; this is reproduced, not corrected, so that teacher
action counts (and the > 500 filter) match the released episodes.
Agents fly at a fixed altitude, ground level + 50 m: pass the map's ground level to put the whole path
(and the start pose) there; without it the human altitudes are kept.
"""

from __future__ import annotations

import math
from itertools import pairwise

import numpy as np

from hett_uav.citynav.formats import Episode
from hett_uav.citynav.geo import Pose
from hett_uav.citynav.teacher import MAX_TEACHER_ACTIONS, teacher_rollout

FLY_ALT_AGL_M = 50.0
STEP_M = 5.0
MAX_DIST_MARKER_TO_TARGET_M = 30.0
MAX_ACTIONS = 500

Point = tuple[float, float, float]


def fly_altitude(ground_level_m: float) -> float:
    """The fixed flying altitude (absolute z) over a map: ground level + 50 m."""
    return float(ground_level_m) + FLY_ALT_AGL_M


def _stride_points(src: np.ndarray, dst: np.ndarray, step_m: float) -> list[np.ndarray]:
    """src, then points every step_m towards dst, then dst (the last stride is step_m to 2 step_m long)."""
    d = float(np.linalg.norm(dst - src))
    stride = (dst - src) / (d + 0.01) * step_m
    return [src + i * stride for i in range(int(d / step_m))] + [dst]


def start_pose(episode: Episode, ground_level_m: float | None = None) -> Pose:
    """(x, y, z, yaw_rad) of the start; z = ground + 50 m when ground_level_m is given."""
    x, y, z, yaw = episode.start_pose()
    return (x, y, fly_altitude(ground_level_m) if ground_level_m is not None else z, yaw)


def interpolate_path(points_xyz, final_marker_xyz, step_m: float = STEP_M) -> list[Point]:
    """The released interpolation: from points_xyz[0] through points_xyz and the final marker in step_m
    strides, keeping a point only when it is more than step_m from the last kept one."""
    if step_m <= 0:
        raise ValueError(f"step_m must be positive, got {step_m}")
    waypoints = np.array([tuple(p[:3]) for p in points_xyz] + [tuple(final_marker_xyz[:3])], dtype=np.float64)
    if waypoints.ndim != 2 or waypoints.shape[1] != 3 or len(waypoints) < 2:
        raise ValueError("interpolate_path needs at least one (x, y, z) point and a final marker")
    path = [waypoints[0]]
    for src, dst in pairwise(waypoints):
        for p in _stride_points(src, dst, step_m):
            if np.linalg.norm(path[-1] - p) > step_m:
                path.append(p)
    return [(float(p[0]), float(p[1]), float(p[2])) for p in path]


def reference_path(episode: Episode, step_m: float = STEP_M, ground_level_m: float | None = None) -> list[Point]:
    """The path the teacher follows: start, points > step_m apart along the human trajectory, final marker.

    With ground_level_m, every point is put at the fixed altitude ground + 50 m first (as the released
    loader's fix_altitude does), so the teacher never climbs or descends.
    """
    pts = [p[:3] for p in episode.poses()]
    marker = episode.final_marker_xyz
    if ground_level_m is not None:
        z = fly_altitude(ground_level_m)
        pts = [(p[0], p[1], z) for p in pts]
        marker = (marker[0], marker[1], z)
    return interpolate_path(pts, marker, step_m)


def episode_rollout(episode: Episode, ground_level_m: float | None = None, step_m: float = STEP_M,
                    max_actions: int = MAX_TEACHER_ACTIONS) -> tuple[list[int], list[Pose]]:
    """The teacher's (actions, poses) for an episode, from its start pose along its reference path."""
    return teacher_rollout(start_pose(episode, ground_level_m), reference_path(episode, step_m, ground_level_m),
                           max_actions=max_actions)


def episode_actions(episode: Episode, ground_level_m: float | None = None, step_m: float = STEP_M,
                    max_actions: int = MAX_TEACHER_ACTIONS) -> list[int]:
    """The teacher's discrete actions for an episode (ending in STOP unless it gave up after max_actions)."""
    return episode_rollout(episode, ground_level_m, step_m, max_actions)[0]


def filter_reason(episode: Episode, ground_level_m: float | None = None,
                  max_dist_marker_to_target_m: float = MAX_DIST_MARKER_TO_TARGET_M,
                  max_actions: int = MAX_ACTIONS) -> str | None:
    """Why the released generator drops this episode, or None to keep it.

    Dropped: `dist_marker_to_target` > 30 m, or a teacher action sequence (STOP included) longer than 500.
    """
    d = float(episode.dist_marker_to_target)
    if not math.isfinite(d) or d > max_dist_marker_to_target_m:
        return f"dist_marker_to_target {d:.1f} m > {max_dist_marker_to_target_m:g} m"
    n = len(episode_actions(episode, ground_level_m, max_actions=max_actions))
    if n > max_actions:
        return f"more than {max_actions} teacher actions"
    return None


def keep_episodes(episodes: list[Episode], ground_level_m: dict[str, float] | None = None) -> list[Episode]:
    """The episodes filter_reason keeps; ground levels per map name (fixed altitude) if given."""
    out = []
    for ep in episodes:
        g = None if ground_level_m is None else ground_level_m.get(ep.map_name)
        if filter_reason(ep, g) is None:
            out.append(ep)
    return out
