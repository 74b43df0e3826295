"""The world the vehicle flies in: one CityNav map (raster, renderer) and its geodetic frame."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hett_uav.citynav.geo import GeoAnchor, MapGeo, default_anchor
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

    @classmethod
    def from_raster(cls, raster, anchor: GeoAnchor | None = None) -> "World":
        x_min, y_min, x_max, y_max = raster.bounds
        return cls(raster.name, x_min, y_min, x_max, y_max, float(raster.ground_level_m),
                   MapGeo(anchor or default_anchor(raster.name)), raster)

    @classmethod
    def flat(cls, name: str, x_min: float, y_min: float, x_max: float, y_max: float, ground_level_m: float,
             anchor: GeoAnchor | None = None) -> "World":
        """A world without imagery (telemetry-only tests and benches); the camera refuses to start."""
        return cls(name, x_min, y_min, x_max, y_max, ground_level_m, MapGeo(anchor or default_anchor(name)))

    @classmethod
    def load(cls, data_root: str | Path | None, map_name: str | None) -> "World":
        """Load a map from a data root (the built-in synthetic city when `data_root` is None)."""
        from hett_uav.citynav.cache import default_map_name, ensure_data
        from hett_uav.citynav.raster import load_map

        root = ensure_data(data_root)
        name = map_name or default_map_name(root)
        return cls.from_raster(load_map(root, name))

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

        return Renderer(self.raster)


def parse_start(text: str) -> tuple[float, float, float]:
    """`"x,y,yaw_rad"` -> floats, with an error naming the bad part."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise WorldError(f"--start wants x,y,yaw_rad (three numbers), got {text!r}")
    try:
        return tuple(float(p) for p in parts)  # type: ignore[return-value]
    except ValueError:
        raise WorldError(f"--start wants x,y,yaw_rad as numbers, got {text!r}") from None
