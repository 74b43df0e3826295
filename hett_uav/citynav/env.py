"""The CityNav environment on the task world: one flight's logic, a Gymnasium env, a batch runner.

`Flight` is one episode being flown: the pose, the trajectory logged one pose per primitive step
(5 m of horizontal travel, or one turn / climb), and the end of the episode. Everything that flies
an episode goes through it: `CityNavEnv` (one episode, the Gymnasium API) and `fly_batch` (a
`NavAgent` over a batch of Tasks in lock step, one act() per macro-step; the evaluator and DAgger's
student rollouts).

`CityNavEnv(bench, split)` is a `gymnasium.Env`:
* `reset(*, seed=None, options=None) -> (obs, info)` picks a Task with the env's seeded generator
  (`options` may name one by `episode_index` or `episode_id`) and starts at its start pose, at
  ground + 50 m;
* `step(action) -> (obs, reward, terminated, truncated, info)` applies one of the six CityNav
  actions; terminated = the agent chose STOP, truncated = the step limit was reached or the agent
  left the map;
* `move_to(pose)`, `fly_towards`, `rotate`, `forward`: the continuous moves map-based agents use,
  returning the same five values, every 5 m of travel counted (and logged) as one primitive step.

obs = {pose (x, y, z, yaw_rad) float64, rgb (224, 224, 3) uint8, depth_m (256, 256) float32,
       nav_map (3, 240, 240) float32 (view, explored, landmark)}; rgb/depth_m and nav_map can be
       turned off.
What an agent knows from the start is in reset's info: instruction, landmarks (polygons in xy_map),
task. reward = the decrease of the 2-D distance to the target over the step (metres). By default
episodes with dist_marker_to_target > 30 m are left out, as the released loader does; the other
released filter (more than 500 teacher actions) costs a teacher rollout per episode, so it is
`episodes.keep_episodes`' job (pass the kept Tasks as `tasks=`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hett_uav.citynav.episodes import MAX_DIST_MARKER_TO_TARGET_M
from hett_uav.citynav.geo import Pose, wrap_pi
from hett_uav.citynav.navmap import CHANNELS, NAV_SIZE_PX, NavigationMap
from hett_uav.citynav.render import DEPTH_SIZE, RGB_SIZE
from hett_uav.citynav.tasks import Benchmark, NavAgent, Task
from hett_uav.citynav.teacher import FORWARD_M, Action, apply_action, to_action
from hett_uav.errors import HettError

MAX_STEPS = 500
LOG_STEP_M = FORWARD_M


class EnvError(HettError):
    """An env call that cannot be served (no episodes, an unknown episode, a step after the end)."""


def straight_poses(
    pose: Sequence[float], target: Sequence[float], step_m: float = LOG_STEP_M
) -> list[Pose]:
    """The logged poses of a move from `pose` to `target` (x, y, z, yaw): one every 5 m of
    horizontal travel (the primitive steps it counts as), the last one the target itself; a turn in
    place logs one pose."""
    x0, y0, z0, _ = (float(v) for v in pose)
    x1, y1, z1, yaw1 = (float(v) for v in target)
    d = math.hypot(x1 - x0, y1 - y0)
    n = max(1, math.ceil(d / step_m - 1e-9))
    out = []
    for k in range(1, n):
        f = k * step_m / d
        out.append((x0 + f * (x1 - x0), y0 + f * (y1 - y0), z0 + f * (z1 - z0), yaw1))
    out.append((x1, y1, z1, yaw1))
    return out


class Flight:
    """One episode being flown: pose, trajectory (one pose per primitive step), decisions, end.

    `max_steps` (None = no limit) and `bounds` (x_min, y_min, x_max, y_max; None = leaving the map
    does not end the episode) are the two truncations; `nav_map` keeps the episode's navigation map
    up to date.
    """

    def __init__(
        self,
        task: Task,
        max_steps: int | None = MAX_STEPS,
        bounds: tuple[float, float, float, float] | None = None,
        nav_map: bool = False,
    ):
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.task = task
        self.max_steps = max_steps
        self.bounds = bounds
        self.pose: Pose = tuple(float(v) for v in task.start)  # type: ignore[assignment]
        self.trajectory: list[Pose] = [self.pose]
        self.steps = 0
        self.decisions: list[dict[str, Any]] = []  # what the agent predicted, one per act()
        self.decision_at: list[int] = []  # trajectory index of the pose each decision was taken at
        self.terminated = False
        self.truncated = False
        self.left_map = False
        self.end_reason = ""
        self.nav_map = NavigationMap(task.frame, task.landmarks) if nav_map else None
        if self.nav_map is not None:
            self.nav_map.update(self.pose)

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    def distance_to_target_m(self, pose: Sequence[float] | None = None) -> float:
        p = self.pose if pose is None else pose
        return math.hypot(p[0] - self.task.target_xy[0], p[1] - self.task.target_xy[1])

    def record(self, info: dict[str, Any]) -> None:
        """Log an agent's decision at the current pose."""
        self.decisions.append(info)
        self.decision_at.append(len(self.trajectory) - 1)

    def _require_running(self) -> None:
        if self.done:
            raise EnvError("the episode has ended; call reset()")

    def _advance(self, poses: Sequence[Pose]) -> float:
        """Log poses (one per primitive step) up to the step limit, check truncations; reward."""
        before = self.distance_to_target_m()
        for p in poses:
            if self.max_steps is not None and self.steps >= self.max_steps:
                break
            self.pose = p
            self.trajectory.append(p)
            self.steps += 1
            if self.nav_map is not None:
                self.nav_map.update(p)
        if self.bounds is not None:
            x0, y0, x1, y1 = self.bounds
            self.left_map = not (x0 <= self.pose[0] <= x1 and y0 <= self.pose[1] <= y1)
        if self.left_map:
            self.truncated, self.end_reason = True, "left_map"
        elif self.max_steps is not None and self.steps >= self.max_steps:
            self.truncated, self.end_reason = True, "max_steps"
        return before - self.distance_to_target_m()

    def move_to(self, target: Sequence[float]) -> float:
        """Fly straight to target (x, y, z, yaw_rad), logged every 5 m (`straight_poses`)."""
        self._require_running()
        return self._advance(straight_poses(self.pose, target))

    def act(self, action: int) -> float:
        """One discrete CityNav action; STOP ends the episode (and counts as a step)."""
        self._require_running()
        a = to_action(action)
        if a == Action.STOP:
            return self.stop()
        return self._advance([apply_action(self.pose, a)])

    def stop(self, reason: str = "stop") -> float:
        self._require_running()
        self.steps += 1
        self.terminated, self.end_reason = True, reason
        return 0.0


def fly_batch(
    agent: NavAgent,
    bench: Benchmark,
    tasks: Sequence[Task],
    max_steps: int | None = None,
    end_off_map: bool = False,
) -> list[Flight]:
    """Fly `agent` over `tasks` in lock step: one act() per macro-step for the whole batch, each
    Step a straight move (`Flight.move_to`) or the stop. Episodes end when the agent stops, when it
    has had `agent.max_calls` calls (end_reason "max_calls"), or by the flights' truncations (off by
    default, as the released evaluators neither cap primitive steps nor end an episode that leaves
    the map)."""
    tasks = list(tasks)
    agent.reset(tasks)
    flights = [Flight(t, max_steps, _bounds(bench, t) if end_off_map else None) for t in tasks]
    n = len(flights)
    for _ in range(agent.max_calls):
        active = [i for i in range(n) if not flights[i].done]
        if not active:
            break
        obs: list[Any] = [None] * n
        if agent.needs_observation:
            for i in active:
                obs[i] = bench.renderer(tasks[i].map_name).render(*flights[i].pose)
        steps = agent.act(obs, [f.pose for f in flights])
        for i in active:
            st, f = steps[i], flights[i]
            f.record(st.info)
            if st.stop:
                f.stop(st.info.get("reason", "stop"))
            else:
                f.move_to(st.pose)
    for f in flights:
        if not f.done:
            f.end_reason = "max_calls"
    return flights


def _bounds(bench: Benchmark, task: Task) -> tuple[float, float, float, float]:
    return tuple(float(v) for v in bench.raster(task.map_name).bounds)  # type: ignore[return-value]


class CityNavEnv(gym.Env):
    """Episodes of one split (or given Tasks) of a Benchmark, flown in the crop renderer."""

    metadata = {"render_modes": []}
    n_actions = len(Action)

    def __init__(
        self,
        bench: Benchmark | str | Path,
        split: str = "train_seen",
        *,
        refined: bool = True,
        tasks: Sequence[Task] | None = None,
        difficulty: str | None = None,
        max_steps: int = MAX_STEPS,
        render: bool = True,
        nav_map: bool = True,
        filter_episodes: bool = True,
    ):
        self.bench = bench if isinstance(bench, Benchmark) else Benchmark(bench, refined=refined)
        self.split = split
        chosen = list(tasks) if tasks is not None else list(self.bench.tasks(split))
        if difficulty is not None:
            chosen = [t for t in chosen if t.difficulty == difficulty]
        if filter_episodes:
            chosen = [
                t for t in chosen if t.episode.dist_marker_to_target <= MAX_DIST_MARKER_TO_TARGET_M
            ]
        if not chosen:
            raise EnvError(
                f"split {split!r} of {self.bench.root or 'this benchmark'} has no episodes"
            )
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.tasks = chosen
        self.max_steps = int(max_steps)
        self.render_obs = render
        self.use_nav_map = nav_map
        self.action_space = spaces.Discrete(len(Action))
        obs = {"pose": spaces.Box(-np.inf, np.inf, (4,), np.float64)}
        if render:
            obs["rgb"] = spaces.Box(0, 255, (RGB_SIZE, RGB_SIZE, 3), np.uint8)
            obs["depth_m"] = spaces.Box(-np.inf, np.inf, (DEPTH_SIZE, DEPTH_SIZE), np.float32)
        if nav_map:
            obs["nav_map"] = spaces.Box(
                0.0, 1.0, (len(CHANNELS), NAV_SIZE_PX, NAV_SIZE_PX), np.float32
            )
        self.observation_space = spaces.Dict(obs)
        self.flight: Flight | None = None

    # -- episode selection ------------------------------------------------------------------------
    def _choose(self, options: dict | None) -> Task:
        options = options or {}
        if "episode_index" in options:
            i = int(options["episode_index"])
            if not 0 <= i < len(self.tasks):
                raise EnvError(f"episode_index {i} outside 0..{len(self.tasks) - 1}")
            return self.tasks[i]
        if "episode_id" in options:
            want = options["episode_id"]
            want = want if isinstance(want, str) else "/".join(str(v) for v in want)
            for t in self.tasks:
                if t.episode_id == want:
                    return t
            raise EnvError(f"episode {want} is not in split {self.split!r}")
        return self.tasks[int(self.np_random.integers(len(self.tasks)))]

    @property
    def task(self) -> Task:
        if self.flight is None:
            raise EnvError("call reset() before step()")
        return self.flight.task

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; the same seed picks the same episode and so gives the same rollout."""
        super().reset(seed=seed)
        task = self._choose(options)
        self.flight = Flight(
            task, self.max_steps, _bounds(self.bench, task), nav_map=self.use_nav_map
        )
        info = self._info()
        info.update(instruction=task.instruction, landmarks=task.landmarks, task=task)
        return self._obs(), info

    # -- observations -----------------------------------------------------------------------------
    def _obs(self) -> dict:
        f = self.flight
        obs = {"pose": np.array(f.pose, dtype=np.float64)}
        if self.render_obs:
            o = self.bench.renderer(f.task.map_name).render(*f.pose)
            obs["rgb"], obs["depth_m"] = o.rgb, o.depth_m.astype(np.float32, copy=False)
        if f.nav_map is not None:
            obs["nav_map"] = f.nav_map.as_array()
        return obs

    def _info(self) -> dict:
        f = self.flight
        return {
            "episode_id": f.task.episode_id,
            "map_name": f.task.map_name,
            "steps": f.steps,
            "trajectory": list(f.trajectory),
            "distance_to_target_m": f.distance_to_target_m(),
            "target_xy": f.task.target_xy,
            "left_map": f.left_map,
            "end_reason": f.end_reason,
        }

    # -- stepping ---------------------------------------------------------------------------------
    def _result(self, reward: float):
        f = self.flight
        return self._obs(), float(reward), bool(f.terminated), bool(f.truncated), self._info()

    def _running(self) -> Flight:
        if self.flight is None:
            raise EnvError("call reset() before step()")
        return self.flight

    def step(self, action: int):
        """One CityNav action: 0 STOP, 1 FORWARD, 2 TURN_RIGHT, 3 TURN_LEFT, 4 UP, 5 DOWN."""
        return self._result(self._running().act(int(action)))

    def move_to(self, pose: Sequence[float]):
        """Fly straight to pose (x, y, z, yaw_rad), one primitive step per 5 m."""
        return self._result(self._running().move_to(pose))

    def forward(self, distance_m: float = FORWARD_M):
        """Fly distance_m along the current heading."""
        f = self._running()
        if distance_m < 0 or not math.isfinite(distance_m):
            raise ValueError(f"distance must be a finite number >= 0, got {distance_m}")
        x, y, z, yaw = f.pose
        d = float(distance_m)
        return self.move_to((x + d * math.cos(yaw), y + d * math.sin(yaw), z, yaw))

    def rotate(self, angle_rad: float):
        """Turn in place by angle_rad (CCW positive); one primitive step."""
        x, y, z, yaw = self._running().pose
        return self.move_to((x, y, z, wrap_pi(yaw + float(angle_rad))))

    def fly_towards(self, x_m: float, y_m: float, max_m: float = 50.0):
        """Turn to face (x_m, y_m) and fly towards it, at most max_m (stopping on it if nearer)."""
        x, y, z, yaw = self._running().pose
        d = math.hypot(x_m - x, y_m - y)
        if d <= 1e-9:
            return self.move_to((x, y, z, yaw))
        b = math.atan2(y_m - y, x_m - x)
        s = min(d, float(max_m))
        return self.move_to((x + s * math.cos(b), y + s * math.sin(b), z, b))

    def stop(self):
        """End the episode by choosing STOP."""
        return self.step(Action.STOP)
