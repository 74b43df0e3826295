"""The 410 m navigation frame the HETT policy reasons in, and the landmark map rasterised on it.

A map's navigation frame is a 410 m x 410 m square anchored at the map's (x_min, y_max) corner
(citynav-format.md, "Navigation map"). Positions inside it are expressed as unit coordinates

    u = (x - x_min) / 410      (0 at the west edge, 1 at the east edge; column direction)
    v = (y_max - y) / 410      (0 at the north edge, 1 at the south edge; row direction)

so (u, v) index a top-down image of the frame exactly like a raster's (col, row). The network's goal
g_t, the training label "goal normalised in the 410 m map frame", the landmark map and the historical
grid all use these coordinates; `NavFrame` converts both ways.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from hett_uav.errors import HettError

NAV_FRAME_SIZE_M = 410.0
ALT_SCALE_M = 100.0  # pose feature: (z - ground) / 100 m, so the fixed 50 m AGL reads 0.5


class FrameError(HettError):
    """Bad navigation-frame geometry or landmark polygons."""


Polygon = Sequence[Sequence[float]]


@dataclass(frozen=True)
class NavFrame:
    """Geometry of one map's navigation frame: anchor (x_min, y_max) in xy_map and the ground level."""

    x_min: float
    y_max: float
    ground_level_m: float
    size_m: float = NAV_FRAME_SIZE_M

    def __post_init__(self) -> None:
        for name in ("x_min", "y_max", "ground_level_m", "size_m"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise FrameError(f"NavFrame.{name} must be a finite number, got {value!r}")
        if self.size_m <= 0:
            raise FrameError(f"NavFrame.size_m must be positive, got {self.size_m}")

    @classmethod
    def from_bounds(cls, bounds: object) -> "NavFrame":
        """From anything with x_min, y_max and ground_level_m (a MapBounds, a MapRaster)."""
        try:
            return cls(float(bounds.x_min), float(bounds.y_max), float(bounds.ground_level_m))  # type: ignore[attr-defined]
        except AttributeError as e:
            raise FrameError(f"{type(bounds).__name__} has no x_min / y_max / ground_level_m: {e}") from e

    def xy_to_unit(self, x: float, y: float) -> tuple[float, float]:
        """xy_map metres -> (u, v) unit coordinates (not clipped; outside the frame is < 0 or > 1)."""
        return ((x - self.x_min) / self.size_m, (self.y_max - y) / self.size_m)

    def unit_to_xy(self, u: float, v: float) -> tuple[float, float]:
        """(u, v) unit coordinates -> xy_map metres."""
        return (self.x_min + u * self.size_m, self.y_max - v * self.size_m)

    def pose_features(self, x: float, y: float, z: float, yaw_rad: float) -> np.ndarray:
        """The 5 pose features the network embeds: (u, v, (z - ground) / 100 m, sin yaw, cos yaw)."""
        u, v = self.xy_to_unit(x, y)
        return np.array(
            [u, v, (z - self.ground_level_m) / ALT_SCALE_M, math.sin(yaw_rad), math.cos(yaw_rad)],
            dtype=np.float32,
        )

    def landmark_map(self, polygons: Sequence[Polygon], size_px: int) -> np.ndarray:
        """Rasterise filled landmark polygons (xy_map) on a (size_px, size_px) float32 map of the frame.

        Pixel (row, col) covers v in [row, row+1) / size_px and u in [col, col+1) / size_px; landmark
        pixels are 1.0, the rest 0.0. Polygons partly outside the frame are clipped by the raster.
        """
        from hett_uav.citynav.navmap import NavFrame as RasterFrame
        from hett_uav.citynav.navmap import landmark_map

        checked = []
        for i, poly in enumerate(polygons):
            pts = np.asarray(poly, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] < 2 or pts.shape[0] < 3:
                raise FrameError(
                    f"landmark polygon {i} must be a list of at least 3 (x, y) points, got shape {pts.shape}"
                )
            if not np.all(np.isfinite(pts[:, :2])):
                raise FrameError(f"landmark polygon {i} has non-finite coordinates")
            checked.append(pts[:, :2])
        return landmark_map(checked, RasterFrame(self.x_min, self.y_max, self.size_m, int(size_px)))
