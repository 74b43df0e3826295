"""The world the vehicle flies in: one CityNav map (raster, renderer) and its geodetic frame."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from hett_uav.citynav.geo import GeoAnchor, MapGeo, default_anchor, load_anchors
from hett_uav.errors import HettError


class WorldError(HettError):
    """A start pose or map that the vehicle cannot use."""


@dataclass
class World:
    """A map's bounds, ground level and geo frame; `raster` is None for a camera-less flat world."""

    name: str
    x_min: float
    y_min: float
    x_max: float
    y_max: float
    ground_level_m: float
    geo: MapGeo
    raster: object = None
    pyramid: object = None  # the renderer's pyramid of `raster`, when it was loaded with the map

    @classmethod
    def from_raster(cls, raster, anchor: GeoAnchor | None = None) -> World:
        x_min, y_min, x_max, y_max = raster.bounds
        return cls(raster.name, x_min, y_min, x_max, y_max, float(raster.ground_level_m),
                   MapGeo(anchor or default_anchor(raster.name)), raster)

    @classmethod
    def flat(cls, name: str, x_min: float, y_min: float, x_max: float, y_max: float, ground_level_m: float,
             anchor: GeoAnchor | None = None) -> World:
        """A world without imagery (telemetry-only tests and benches); the camera refuses to start."""
        return cls(name, x_min, y_min, x_max, y_max, ground_level_m, MapGeo(anchor or default_anchor(name)))

    @classmethod
    def load(cls, data_root: str | Path | None, map_name: str | None) -> World:
        """Load a map from a data root (the built-in synthetic city when `data_root` is None)."""
        import dataclasses

        from hett_uav.citynav.cache import default_map_name, ensure_data
        from hett_uav.citynav.decoded import load_map_and_pyramid

        root = ensure_data(data_root)
        name = map_name or default_map_name(root)
        raster, pyramid = load_map_and_pyramid(root, name)  # memory-mapped once the built-in map is cached
        world = cls.from_raster(raster, default_anchor(name, load_anchors_of(root)))
        return dataclasses.replace(world, pyramid=pyramid)

    @classmethod
    def synthetic(cls, name: str = "birmingham_block_0", size_px: int = 4001, ground_level_m: float = 10.0,
                  seed: int = 0) -> World:
        """A textured map with box buildings, full CityNav block size by default (benches, demos)."""
        import numpy as np

        from hett_uav.citynav.raster import MapRaster

        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:size_px, 0:size_px]
        rgb = np.stack([(xx * 7) % 256, (yy * 5) % 256, ((xx // 64 + yy // 64) % 2) * 180], -1).astype(np.uint8)
        height = np.full((size_px, size_px), np.nan, np.float32)
        for _ in range(max(1, size_px // 100)):
            r, c = rng.integers(0, max(1, size_px - 300), 2)
            h, w = rng.integers(80, 300, 2)
            height[r:r + h, c:c + w] = ground_level_m + float(rng.uniform(4.0, 40.0))
            rgb[r:r + h, c:c + w] = rng.integers(0, 255, 3)
        half = size_px * 0.1 / 2
        raster = MapRaster(name, rgb, height, x_min=-half, y_max=half, res_m=0.1, ground_level_m=ground_level_m)
        return cls.from_raster(raster)

    @property
    def centre_xy(self) -> tuple[float, float]:
        return (0.5 * (self.x_min + self.x_max), 0.5 * (self.y_min + self.y_max))

    def contains_xy(self, x_m: float, y_m: float, margin_m: float = 0.0) -> bool:
        return (self.x_min - margin_m <= x_m <= self.x_max + margin_m) and (
            self.y_min - margin_m <= y_m <= self.y_max + margin_m)

    def renderer(self):
        """A CityNav renderer for this map (built on demand: it keeps an image pyramid)."""
        if self.raster is None:
            raise WorldError(f"map {self.name}: no raster loaded, so there is no camera image")
        from hett_uav.citynav.render import Renderer

        return Renderer(self.raster, pyramid=self.pyramid)


def load_anchors_of(data_root: str | Path) -> dict[str, GeoAnchor] | None:
    """The data root's `rgbd/anchors.json` if it has one (the agent reads the same file), else None."""
    from hett_uav.citynav.layout import DataRoot

    path = DataRoot(data_root).anchors_path
    return load_anchors(path) if path.exists() else None


def parse_start(text: str) -> tuple[float, float, float]:
    """`"x,y[,yaw_rad]"` -> floats (yaw 0 = east when left out), with an error naming the bad part."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise WorldError(f"--start wants x,y or x,y,yaw_rad (two or three numbers), got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise WorldError(f"--start wants x,y[,yaw_rad] as numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise WorldError(f"--start wants finite numbers, got {text!r}")
    return (vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0)
