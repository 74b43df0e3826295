"""The navigation frame and map of map-based CityNav agents (HETT, MGP): one frame for every coordinate.

A map's navigation frame is a 410 m x 410 m square anchored at the map's top-left corner (x_min, y_max)
(citynav-format.md, "Navigation map"); it covers any 400 m block. Positions in it are unit coordinates

    u = (x - x_min) / 410      (0 at the west edge, 1 at the east edge; column direction)
    v = (y_max - y) / 410      (0 at the north edge, 1 at the south edge; row direction)

so (u, v) * size_px is the (column, row) of a north-up map image like the orthophoto. The network's goal
g_t, the training labels, the landmark map and the historical grid all use these coordinates.
Channels of the map: view area (the current camera footprint), explored area (every footprint so far),
landmarks (the polygons of the landmarks the instruction names).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from hett_uav.errors import HettError

NAV_SIZE_M = 410.0
NAV_SIZE_PX = 240
ALT_SCALE_M = 100.0  # pose feature: (z - ground) / 100 m, so the fixed 50 m AGL reads 0.5
CHANNELS = ("view", "explored", "landmark")

Polygon = Sequence[Sequence[float]]


class FrameError(HettError, ValueError):
    """Bad navigation-frame geometry or landmark polygons."""


@dataclass(frozen=True)
class NavFrame:
    """One map's navigation frame: anchor (x_min, y_max) in xy_map, ground level, size in metres and pixels.

    xy_map metres <-> unit (u east, v south) <-> pixel (col, row) of a size_px map; the methods take
    floats or numpy arrays alike.
    """

    x_min: float
    y_max: float
    ground_level_m: float
    size_m: float = NAV_SIZE_M
    size_px: int = NAV_SIZE_PX

    def __post_init__(self) -> None:
        for name in ("x_min", "y_max", "ground_level_m", "size_m"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise FrameError(f"NavFrame.{name} must be a finite number, got {value!r}")
        if not (self.size_m > 0 and self.size_px > 0):
            raise FrameError(f"a navigation frame needs a positive size, got {self.size_m} m, {self.size_px} px")

    @classmethod
    def from_bounds(cls, bounds: object) -> NavFrame:
        """From anything with x_min, y_max and ground_level_m (a MapBounds, a MapRaster)."""
        try:
            return cls(float(bounds.x_min), float(bounds.y_max), float(bounds.ground_level_m))  # type: ignore[attr-defined]
        except AttributeError as e:
            raise FrameError(f"{type(bounds).__name__} has no x_min / y_max / ground_level_m: {e}") from e

    def with_size_px(self, size_px: int) -> NavFrame:
        """The same frame rasterised at another resolution."""
        return self if size_px == self.size_px else dataclasses.replace(self, size_px=int(size_px))

    @property
    def px_per_m(self) -> float:
        return self.size_px / self.size_m

    def xy_to_unit(self, x_m, y_m):
        """xy_map metres -> (u, v) unit coordinates (not clipped; outside the frame is < 0 or > 1)."""
        return ((x_m - self.x_min) / self.size_m, (self.y_max - y_m) / self.size_m)

    def unit_to_xy(self, u, v):
        """(u, v) unit coordinates -> xy_map metres."""
        return (self.x_min + u * self.size_m, self.y_max - v * self.size_m)

    def xy_to_px(self, x_m, y_m):
        """xy_map -> fractional (col, row) in pixel-edge units (pixel (r, c) spans [c, c+1) x [r, r+1))."""
        u, v = self.xy_to_unit(x_m, y_m)
        return u * self.size_px, v * self.size_px

    def px_to_xy(self, col, row):
        return self.unit_to_xy(col / self.size_px, row / self.size_px)

    def pose_features(self, x: float, y: float, z: float, yaw_rad: float) -> np.ndarray:
        """The 5 pose features the network embeds: (u, v, (z - ground) / 100 m, sin yaw, cos yaw)."""
        u, v = self.xy_to_unit(x, y)
        return np.array(
            [u, v, (z - self.ground_level_m) / ALT_SCALE_M, math.sin(yaw_rad), math.cos(yaw_rad)],
            dtype=np.float32,
        )

    def landmark_map(self, polygons: Sequence[Polygon], size_px: int | None = None) -> np.ndarray:
        """Filled landmark polygons (xy_map) on a (size_px, size_px) float32 map of the frame (1 inside).

        Pixel (row, col) covers v in [row, row+1) / size_px and u in [col, col+1) / size_px; polygons
        partly outside the frame are clipped. FrameError names a malformed polygon.
        """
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
        return landmark_map(checked, self, size_px)


def _fill(img: np.ndarray, polygon_xy: Sequence[Sequence[float]], frame: NavFrame, value: float = 1.0) -> None:
    pts = np.asarray(polygon_xy, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 3:
        return
    cols, rows = frame.xy_to_px(pts[:, 0], pts[:, 1])
    # cv2 fills pixel centres; shift=4 keeps 1/16 px precision, -0.5 moves edge units to centre units.
    # Far-away vertices are clamped so int32 cannot overflow; the raster clips the rest.
    lim = 4.0 * frame.size_px
    edge = np.clip(np.stack([cols - 0.5, rows - 0.5], axis=1), -lim, lim)
    poly = np.round(edge * 16).astype(np.int32)
    cv2.fillPoly(img, [poly], float(value), lineType=cv2.LINE_8, shift=4)


def landmark_map(polygons_xy: Iterable[Sequence[Sequence[float]]], frame: NavFrame,
                 size: int | None = None) -> np.ndarray:
    """Rasterise landmark polygons (xy_map) into a (size, size) float32 mask of the navigation frame."""
    if size is not None:
        frame = frame.with_size_px(size)
    img = np.zeros((frame.size_px, frame.size_px), dtype=np.float32)
    for poly in polygons_xy:
        _fill(img, poly, frame)
    return img


def footprint_xy(x_m: float, y_m: float, yaw_rad: float, half_side_m: float) -> np.ndarray:
    """The 4 corners (xy_map) of the camera footprint: a square of half-side A rotated by yaw.

    Order: front-left, front-right, back-right, back-left.
    """
    fx, fy = math.cos(yaw_rad), math.sin(yaw_rad)
    lx, ly = -fy, fx
    a = float(half_side_m)
    return np.array([(x_m + fx * fwd + lx * left, y_m + fy * fwd + ly * left)
                     for fwd, left in ((a, a), (a, -a), (-a, -a), (-a, a))], dtype=np.float64)


class NavigationMap:
    """View / explored / landmark channels of one episode, updated from poses."""

    def __init__(self, frame: NavFrame, landmark_polygons_xy: Iterable[Sequence[Sequence[float]]] = ()):
        self.frame = frame
        self.ground_level_m = frame.ground_level_m
        n = frame.size_px
        self.view = np.zeros((n, n), dtype=np.float32)
        self.explored = np.zeros((n, n), dtype=np.float32)
        self.landmark = landmark_map(list(landmark_polygons_xy), frame)

    def reset(self) -> None:
        self.view[:] = 0.0
        self.explored[:] = 0.0

    def half_side_m(self, z_m: float) -> float:
        """Footprint half-side: the altitude above ground (90 deg field of view)."""
        return max(float(z_m) - self.ground_level_m, 0.0)

    def update(self, pose: Sequence[float]) -> None:
        """Set the view channel to the footprint at pose (x, y, z, yaw_rad) and add it to explored."""
        x, y, z, yaw = (float(v) for v in pose[:4])
        self.view[:] = 0.0
        _fill(self.view, footprint_xy(x, y, yaw, self.half_side_m(z)), self.frame)
        np.maximum(self.explored, self.view, out=self.explored)

    def as_array(self) -> np.ndarray:
        """(3, size_px, size_px) float32 in CHANNELS order."""
        return np.stack([self.view, self.explored, self.landmark])
