"""The benchmark's task world: episodes as Tasks, the data root serving them, the agent protocol.

    bench = Benchmark(root, refined=True)
    tasks = select(bench.tasks("val_unseen"), limit=64, seed=0)

A `Task` is one episode with what an agent may know at its start (instruction, named landmark
polygons, navigation frame, start pose at ground + 50 m). A `NavAgent` is the batched agent
interface that `CityNavEnv` rollouts, the evaluator and DAgger training drive: `reset(tasks)`, then
one `act(observations, poses) -> list[Step]` per macro-step for the whole batch.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from hett_uav.citynav.episodes import fly_altitude, reference_path
from hett_uav.citynav.formats import Episode
from hett_uav.citynav.geo import Pose
from hett_uav.citynav.layout import SPLITS
from hett_uav.citynav.navmap import NavFrame
from hett_uav.errors import DataRootError, HettError

Polygon = list[tuple[float, float]]


class TaskError(HettError):
    """A task request that cannot be served (unknown split or map, bad episode selection)."""


@dataclass
class Task:
    """One episode with what an agent may know at its start: instruction, named landmarks, frame."""

    episode: Episode
    map_name: str
    instruction: str
    landmarks: list[Polygon]
    frame: NavFrame
    start: Pose
    target_xy: tuple[float, float]
    difficulty: str | None = None

    @property
    def episode_id(self) -> str:
        m, o, d = self.episode.episode_id
        return f"{m}/{o}/{d}"

    @property
    def ground_level_m(self) -> float:
        return self.frame.ground_level_m

    def reference_path(self) -> list[tuple[float, float, float]]:
        """The demonstration the teacher follows (start, 5 m strides, marker), at ground + 50 m."""
        return reference_path(self.episode, ground_level_m=self.ground_level_m)


def make_task(
    episode: Episode,
    landmarks: Sequence[Sequence[Sequence[float]]],
    x_min: float,
    y_max: float,
    ground_level_m: float,
    difficulty: str | None = None,
) -> Task:
    """A Task from an episode, its landmark polygons (xy_map), the map's anchor and ground level."""
    x, y, _, yaw = episode.start_pose()
    polys = [[(float(p[0]), float(p[1])) for p in poly] for poly in landmarks if len(poly) >= 3]
    return Task(
        episode,
        episode.map_name,
        episode.instruction,
        polys,
        NavFrame(float(x_min), float(y_max), float(ground_level_m)),
        (x, y, fly_altitude(ground_level_m), yaw),
        episode.target_xy,
        difficulty,
    )


def _polygon_of(obj: Any) -> list:
    contour = getattr(obj, "contour", obj)
    return [list(p[:2]) for p in contour]


class Benchmark:
    """A data root's episodes as Tasks (landmarks matched as released) and a renderer per map.

    Backed by `citynav.dataset.CityNavDataset`; `from_parts` builds an in-memory one for tests.
    """

    def __init__(self, root: str | Path | None, refined: bool = True, max_cached_maps: int = 16):
        self.refined = refined
        self._tasks: dict[str, list[Task]] = {}
        self._rasters: dict[str, Any] = {}
        self._renderers: dict[str, Any] = {}
        self._bounds: dict[str, tuple[float, float, float, float]] = {}
        self.dataset = None
        if root is not None:
            from hett_uav.citynav.dataset import CityNavDataset

            self.dataset = CityNavDataset(root, refined=refined, max_cached_maps=max_cached_maps)

    @classmethod
    def from_parts(cls, rasters: dict, tasks: dict[str, list[Task]]) -> Benchmark:
        """An in-memory benchmark (tests, benches): rasters by map name and tasks by split."""
        w = cls(None)
        w._rasters = dict(rasters)
        w._tasks = {k: list(v) for k, v in tasks.items()}
        return w

    @property
    def root(self) -> Path | None:
        return None if self.dataset is None else self.dataset.root.path

    def raster(self, map_name: str):
        if self.dataset is not None:
            return self.dataset.raster(map_name)
        if map_name not in self._rasters:
            raise TaskError(
                f"map {map_name!r} is not in this benchmark "
                f"(maps: {', '.join(sorted(self._rasters))})"
            )
        return self._rasters[map_name]

    def renderer(self, map_name: str):
        if self.dataset is not None:
            return self.dataset.renderer(map_name)
        if map_name not in self._renderers:
            from hett_uav.citynav.render import Renderer

            self._renderers[map_name] = Renderer(self.raster(map_name))
        return self._renderers[map_name]

    def release_maps(self) -> None:
        """Drop the cached rasters and renderers of a data root's maps (a later use loads them again)."""
        if self.dataset is not None:
            self.dataset.release_maps()

    def map_bounds(self, map_name: str) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of a map in xy_map: leaving it ends an evaluated episode."""
        if map_name not in self._bounds:
            self._bounds[map_name] = tuple(float(v) for v in self.raster(map_name).bounds)
        return self._bounds[map_name]

    def tasks(self, split: str) -> list[Task]:
        """Every episode of `split` as a Task, grouped by map (the renderer cache rarely misses)."""
        if split not in SPLITS:
            raise TaskError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
        if split in self._tasks:
            return self._tasks[split]
        if self.dataset is None:
            raise TaskError(
                f"split {split!r} is not in this in-memory benchmark "
                f"(splits: {', '.join(self._tasks)})"
            )
        ds = self.dataset
        if not ds.has_split(split):
            raise DataRootError(f"split {split!r} has no episode file {ds.episodes_path(split)}")
        episodes = sorted(ds.episodes(split), key=lambda e: e.map_name)
        tasks = []
        for ep in episodes:
            fr = ds.nav_frame(ep.map_name)
            polys = [_polygon_of(o) for o in ds.landmarks_for(ep)]
            if not ep.instruction:
                ep.descriptions = [ds.instruction(ep)]
            tasks.append(
                make_task(
                    ep,
                    polys,
                    fr.x_min,
                    fr.y_max,
                    ds.ground_level(ep.map_name),
                    ds.difficulty_of(ep),
                )
            )
        self._tasks[split] = tasks
        return tasks


def select(tasks: Sequence[Task], limit: int | None = None, seed: int = 0) -> list[Task]:
    """A reproducible subset: all tasks, or `limit` of them drawn without replacement with `seed`,
    in task order."""
    tasks = list(tasks)
    if limit is None or limit >= len(tasks):
        return tasks
    if limit < 1:
        raise TaskError(f"episode limit must be positive, got {limit}")
    idx = sorted(random.Random(seed).sample(range(len(tasks)), limit))
    return [tasks[i] for i in idx]


@dataclass
class Step:
    """An agent's answer for an episode: the pose to move to (x, y, z, yaw_rad) or stop, and its
    predictions."""

    pose: Pose
    stop: bool
    info: dict[str, Any] = field(default_factory=dict)


class NavAgent(Protocol):
    """The batched navigation agent rollouts and the evaluator drive, one act() per macro-step."""

    name: str
    max_calls: int  # act() calls per episode after which the rollout ends it
    needs_observation: bool

    def reset(self, tasks: Sequence[Task]) -> None: ...

    def act(self, observations: Sequence[Any], poses: Sequence[Pose]) -> list[Step]: ...
