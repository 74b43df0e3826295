"""The CityNav environment: a Gymnasium-style discrete-action world, plus the continuous moves HETT uses.

`reset(*, seed=None, options=None) -> (obs, info)` picks an episode (seeded; `options` may name one by
`episode_index` or `episode_id`) and places the agent at its start, at the fixed altitude ground + 50 m.
`step(action) -> (obs, reward, terminated, truncated, info)` applies one of the six CityNav actions;
terminated means the agent chose STOP, truncated means the step limit was reached or the agent left
the map. The continuous moves `fly_towards`, `rotate` and `forward` return the same five values; each
5 m of horizontal travel counts as one primitive step (and is logged as one pose), as HETT counts them.

obs = {rgb (224, 224, 3) uint8, depth_m (256, 256) float32, pose (x, y, z, yaw_rad) float64,
       instruction str, landmarks [(N_i, 2) float64 polygons in xy_map], nav_map (3, 240, 240) float32}.
reward = the decrease of the 2-D distance to the target over the step (metres).
By default episodes with dist_marker_to_target > 30 m are left out, as the released loader does; the
other released filter (more than 500 teacher actions) costs a teacher rollout per episode, so it is
`episodes.keep_episodes`' job (pass its result as `episodes=`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hett_uav.citynav.dataset import CityNavDataset
from hett_uav.citynav.episodes import MAX_DIST_MARKER_TO_TARGET_M, fly_altitude, start_pose
from hett_uav.citynav.formats import Episode
from hett_uav.citynav.geo import wrap_pi
from hett_uav.citynav.navmap import NavigationMap
from hett_uav.citynav.teacher import FORWARD_M, Action, apply_action, move, to_action
from hett_uav.errors import HettError

MAX_STEPS = 500


class CityNavEnv:
    """Episodes of one split of a data root, flown in the crop renderer."""

    n_actions = len(Action)

    def __init__(self, dataset_or_root: CityNavDataset | str | Path, split: str, refined: bool = True,
                 difficulty: str | None = None, max_steps: int = MAX_STEPS, fixed_altitude: bool = True,
                 render: bool = True, nav_map: bool = True, episodes: list[Episode] | None = None,
                 filter_episodes: bool = True):
        if isinstance(dataset_or_root, CityNavDataset):
            self.dataset = dataset_or_root
        else:
            self.dataset = CityNavDataset(dataset_or_root, refined=refined)
        self.split = split
        self.episodes = list(episodes) if episodes is not None else list(self.dataset.episodes(split, difficulty))
        if filter_episodes:
            self.episodes = [e for e in self.episodes if e.dist_marker_to_target <= MAX_DIST_MARKER_TO_TARGET_M]
        if not self.episodes:
            raise HettError(f"split {split!r} of {self.dataset.root.path} has no episodes")
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.max_steps = int(max_steps)
        self.fixed_altitude = fixed_altitude
        self.render_obs = render
        self.use_nav_map = nav_map
        self._rng = np.random.default_rng()
        self.episode: Episode | None = None
        self.pose: tuple[float, float, float, float] | None = None
        self.trajectory: list[tuple[float, float, float, float]] = []
        self.steps = 0
        self.done = False
        self.nav_map: NavigationMap | None = None
        self._landmark_polys: list[np.ndarray] = []
        self._instruction = ""

    # -- episode selection -----------------------------------------------------------------------------
    def _choose(self, options: dict | None) -> Episode:
        options = options or {}
        if "episode_index" in options:
            i = int(options["episode_index"])
            if not 0 <= i < len(self.episodes):
                raise HettError(f"episode_index {i} outside 0..{len(self.episodes) - 1}")
            return self.episodes[i]
        if "episode_id" in options:
            want = tuple(options["episode_id"])
            for ep in self.episodes:
                if ep.episode_id == want:
                    return ep
            raise HettError(f"episode {want} is not in split {self.split!r}")
        return self.episodes[int(self._rng.integers(len(self.episodes)))]

    @property
    def ground_level_m(self) -> float:
        return self.dataset.ground_level(self.episode.map_name)

    @property
    def target_xy(self) -> tuple[float, float]:
        return self.episode.target_xy

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; the same seed picks the same episode and so gives the same rollout."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        ep = self._choose(options)
        self.episode = ep
        ground = self.dataset.ground_level(ep.map_name)
        self.pose = start_pose(ep, ground if self.fixed_altitude else None)
        self.trajectory = [self.pose]
        self.steps = 0
        self.done = False
        self._instruction = self.dataset.instruction(ep)
        landmarks = self.dataset.landmarks_for(ep)
        self._landmark_polys = [np.asarray(o.contour, dtype=np.float64).reshape(-1, 2) for o in landmarks]
        if self.use_nav_map:
            self.nav_map = NavigationMap(self.dataset.nav_frame(ep.map_name), self._landmark_polys)
            self.nav_map.update(self.pose)
        return self._obs(), self._info(left_map=False)

    # -- observations -------------------------------------------------------------------------------
    def _obs(self) -> dict:
        x, y, z, yaw = self.pose
        obs = {"pose": np.array(self.pose, dtype=np.float64), "instruction": self._instruction,
               "landmarks": self._landmark_polys}
        if self.render_obs:
            o = self.dataset.renderer(self.episode.map_name).render(x, y, z, yaw)
            obs["rgb"], obs["depth_m"] = o.rgb, o.depth_m
        if self.nav_map is not None:
            obs["nav_map"] = self.nav_map.as_array()
        return obs

    def _distance_xy(self, pose) -> float:
        gx, gy = self.target_xy
        return math.hypot(pose[0] - gx, pose[1] - gy)

    def _info(self, left_map: bool) -> dict:
        return {"episode_id": self.episode.episode_id, "map_name": self.episode.map_name, "steps": self.steps,
                "trajectory": list(self.trajectory), "distance_to_target_m": self._distance_xy(self.pose),
                "target_xyz": self.episode.target_xyz, "left_map": left_map}

    def _left_map(self) -> bool:
        b = self.dataset.raster(self.episode.map_name).bounds
        x, y = self.pose[0], self.pose[1]
        return not (b[0] <= x <= b[2] and b[1] <= y <= b[3])

    # -- stepping -------------------------------------------------------------------------------------
    def _require_running(self) -> None:
        if self.episode is None:
            raise HettError("call reset() before step()")
        if self.done:
            raise HettError("the episode has ended; call reset()")

    def _advance(self, poses: list, stopped: bool):
        """Log the poses of one call (one per primitive step), update the map and finish the step."""
        before = self._distance_xy(self.pose)
        for p in poses:
            if self.steps >= self.max_steps:
                break
            self.pose = p
            self.trajectory.append(p)
            self.steps += 1
            if self.nav_map is not None:
                self.nav_map.update(p)
        left = self._left_map()
        terminated = stopped
        truncated = (not terminated) and (self.steps >= self.max_steps or left)
        self.done = terminated or truncated
        reward = before - self._distance_xy(self.pose)
        return self._obs(), float(reward), terminated, truncated, self._info(left)

    def step(self, action: int):
        """One discrete CityNav action (0 STOP, 1 FORWARD, 2 TURN_RIGHT, 3 TURN_LEFT, 4 UP, 5 DOWN)."""
        self._require_running()
        a = to_action(action)
        if a == Action.STOP:
            self.steps += 1
            return self._advance([], stopped=True)
        return self._advance([apply_action(self.pose, a)], stopped=False)

    def _straight_poses(self, yaw_rad: float, distance_m: float) -> list:
        """Poses every 5 m (the last chunk shorter) along yaw_rad from the current pose."""
        if distance_m < 0 or not math.isfinite(distance_m):
            raise ValueError(f"distance must be a finite number >= 0, got {distance_m}")
        x, y, z, _ = self.pose
        n = max(1, math.ceil(distance_m / FORWARD_M - 1e-9))
        poses = []
        for k in range(1, n + 1):
            d = min(k * FORWARD_M, distance_m)
            poses.append(move((x, y, z, yaw_rad), d, 0.0, 0.0))
        return poses

    def forward(self, distance_m: float = FORWARD_M):
        """Fly distance_m along the current heading."""
        self._require_running()
        return self._advance(self._straight_poses(self.pose[3], float(distance_m)), stopped=False)

    def rotate(self, angle_rad: float):
        """Turn in place by angle_rad (CCW positive); one primitive step."""
        self._require_running()
        x, y, z, yaw = self.pose
        return self._advance([(x, y, z, wrap_pi(yaw + float(angle_rad)))], stopped=False)

    def fly_towards(self, x_m: float, y_m: float, max_m: float = 50.0):
        """Turn to face (x_m, y_m) and fly towards it, at most max_m (stopping on it if nearer)."""
        self._require_running()
        x, y = self.pose[0], self.pose[1]
        d = math.hypot(x_m - x, y_m - y)
        yaw = math.atan2(y_m - y, x_m - x) if d > 1e-9 else self.pose[3]
        if d <= 1e-9:
            return self._advance([self.pose[:3] + (yaw,)], stopped=False)
        return self._advance(self._straight_poses(yaw, min(d, float(max_m))), stopped=False)

    def stop(self):
        """End the episode by choosing STOP."""
        return self.step(Action.STOP)

    def altitude_m(self) -> float:
        """The fixed flying altitude of the current map (ground + 50 m)."""
        return fly_altitude(self.ground_level_m)
