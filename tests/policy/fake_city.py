"""A hand-made 120 m x 120 m map and a few episodes on it, for the training / evaluation tests."""

from __future__ import annotations

import math

import numpy as np

from hett_uav.citynav.formats import Episode
from hett_uav.citynav.raster import MapRaster
from hett_uav.citynav.tasks import Benchmark, Task, make_task
from hett_uav.policy.model import HettConfig

MAP = "birmingham_block_1"
X_MIN, Y_MAX, SIZE_M, GROUND_M = 0.0, 120.0, 120.0, 10.0
RES_M = 0.1

TINY = dict(darknet_width=0.125, darknet_depth=(0, 0, 1, 1, 0), visual_channels=32, d_model=32, n_head=2,
            n_layer=1, text_dim=32, text_buckets=512, landmark_px=32, max_tokens=32)


def tiny_config(**overrides) -> HettConfig:
    return HettConfig(**{**TINY, **overrides})


def make_raster() -> MapRaster:
    n = int(SIZE_M / RES_M)
    rng = np.random.default_rng(0)
    rgb = (rng.integers(60, 90, (n, n, 3))).astype(np.uint8)
    height = np.full((n, n), GROUND_M, np.float32)
    for k in range(6):  # buildings
        r, c = 100 + 170 * k, 150 + 130 * (k % 4)
        rgb[r: r + 120, c: c + 160] = (200, 200, 210)
        height[r: r + 120, c: c + 160] = GROUND_M + 12
    for row, col, colour in ((300, 900, (220, 30, 30)), (900, 300, (30, 30, 220)), (600, 600, (30, 200, 30))):
        rgb[row: row + 40, col: col + 20] = colour  # cars
        height[row: row + 40, col: col + 20] = GROUND_M + 1.5
    return MapRaster(MAP, rgb, height, X_MIN, Y_MAX, RES_M, GROUND_M)


LANDMARK = [[20.0, 100.0], [40.0, 100.0], [40.0, 80.0], [20.0, 80.0]]
INSTRUCTIONS = ["the red car east of the white hall", "the blue car south of the white hall",
                "the green car in the middle of the square", "the red car near the north east corner"]
TARGETS = [(91.0, 88.0), (31.0, 28.0), (61.0, 58.0), (91.0, 88.0)]
STARTS = [(10.0, 10.0, 0.0), (110.0, 110.0, math.pi), (10.0, 110.0, -math.pi / 2), (60.0, 10.0, math.pi / 2)]


def make_episode(k: int, split: str = "train_seen") -> Episode:
    sx, sy, syaw = STARTS[k % len(STARTS)]
    tx, ty = TARGETS[k % len(TARGETS)]
    mid = ((sx + tx) / 2 + 8.0, (sy + ty) / 2 - 5.0)
    traj = [[sx, sy, GROUND_M + 50, syaw, 0.0], [mid[0], mid[1], GROUND_M + 50, 0.0, 0.0]]
    marker = [tx - 3.0, ty + 2.0, GROUND_M + 2]
    return Episode("birmingham", 1, [100 + k], [0], [INSTRUCTIONS[k % len(INSTRUCTIONS)]], traj, [marker],
                   [[tx, ty, GROUND_M + 1]], 1.0, 3.6, split)


def make_tasks(n: int, split: str = "train_seen", difficulty: str | None = None) -> list[Task]:
    diffs = ("easy", "medium", "hard")
    return [make_task(make_episode(k, split), [LANDMARK], X_MIN, Y_MAX, GROUND_M,
                      difficulty or (diffs[k % 3] if split != "train_seen" else None)) for k in range(n)]


def make_bench(n_train: int = 4, n_val: int = 3) -> Benchmark:
    return Benchmark.from_parts({MAP: make_raster()}, {
        "train_seen": make_tasks(n_train), "val_seen": make_tasks(n_val, "val_seen"),
        "val_unseen": make_tasks(n_val, "val_unseen"), "test_unseen": make_tasks(n_val, "test_unseen")})


def write_root(root) -> None:
    """The fake city as a CityNav data root on disk (both annotation sets, difficulty files)."""
    from pathlib import Path

    from hett_uav.citynav.formats import CityObject, Description, save_descriptions, save_episodes, save_objects
    from hett_uav.citynav.layout import DataRoot
    from hett_uav.citynav.mapinfo import MapBounds, write_bounds_csv
    from hett_uav.citynav.raster import save_map

    root = DataRoot(Path(root))
    raster = make_raster()
    save_map(root, raster)
    n = raster.shape[0]
    write_bounds_csv(root.bounds_path,
                     {MAP: MapBounds(MAP, X_MIN, Y_MAX - SIZE_M, X_MIN + SIZE_M, Y_MAX, n, n, GROUND_M)})
    objs = {1: CityObject(MAP, 1, "White Hall", "Building", [30.0, 90.0, 22.0], [20.0, 20.0, 12.0], [], LANDMARK)}
    descs = {}
    for k in range(len(INSTRUCTIONS)):
        tx, ty = TARGETS[k]
        objs[100 + k] = CityObject(MAP, 100 + k, "", "Car", [tx, ty, GROUND_M + 1], [4.0, 2.0, 1.5],
                                   [INSTRUCTIONS[k]], [[tx - 2, ty - 1], [tx + 2, ty - 1], [tx + 2, ty + 1]])
        descs[100 + k] = [Description("car", ["white hall"], [])]
    save_objects(root.objects_path, {MAP: objs})
    save_descriptions(root.descriptions_path, {MAP: descs})
    for refined in (False, True):
        for split, count in (("train_seen", 4), ("val_seen", 3), ("val_unseen", 3), ("test_unseen", 3)):
            eps = [make_episode(k, split) for k in range(count)]
            save_episodes(root.episodes_path(split, refined=refined), eps)
            if split != "train_seen":
                for d, ep in zip(("easy", "medium", "hard"), eps, strict=True):
                    save_episodes(root.episodes_path(split, d, refined=refined), [ep])
