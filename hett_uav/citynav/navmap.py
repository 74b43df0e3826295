"""The navigation frame and map of map-based CityNav agents (MGP, HETT).

A 410 m x 410 m square anchored at the map's top-left corner (x_min, y_max) covers any 400 m block.
Normalised coordinates: u in [0, 1] grows east (right), v in [0, 1] grows south (down), so that
(u, v) * size_px is the (column, row) of a 240 x 240 map image, north up like the orthophoto.
Channels: view area (the current camera footprint), explored area (every footprint so far), landmarks
(the polygons of the landmarks the instruction names).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import cv2
import numpy as np

NAV_SIZE_M = 410.0
NAV_SIZE_PX = 240
CHANNELS = ("view", "explored", "landmark")


@dataclass(frozen=True)
class NavFrame:
    """xy_map <-> normalised (u right/east, v down/south) <-> pixel (col, row) of a size_px map."""

    x_min: float
    y_max: float
    size_m: float = NAV_SIZE_M
    size_px: int = NAV_SIZE_PX

    def __post_init__(self):
        if not (self.size_m > 0 and self.size_px > 0):
            raise ValueError(f"a navigation frame needs a positive size, got {self.size_m} m, {self.size_px} px")

    @classmethod
    def for_raster(cls, raster, size_m: float = NAV_SIZE_M, size_px: int = NAV_SIZE_PX) -> "NavFrame":
        """The frame of a MapRaster (or anything with x_min and y_max)."""
        return cls(float(raster.x_min), float(raster.y_max), size_m, size_px)

    @property
    def px_per_m(self) -> float:
        return self.size_px / self.size_m

    def xy_to_uv(self, x_m, y_m):
        return ((np.asarray(x_m, dtype=np.float64) - self.x_min) / self.size_m,
                (self.y_max - np.asarray(y_m, dtype=np.float64)) / self.size_m)

    def uv_to_xy(self, u, v):
        return (self.x_min + np.asarray(u, dtype=np.float64) * self.size_m,
                self.y_max - np.asarray(v, dtype=np.float64) * self.size_m)

    def xy_to_px(self, x_m, y_m):
        """xy_map -> fractional (col, row) in pixel-edge units (pixel (r, c) spans [c, c+1) x [r, r+1))."""
        u, v = self.xy_to_uv(x_m, y_m)
        return u * self.size_px, v * self.size_px

    def px_to_xy(self, col, row):
        return self.uv_to_xy(np.asarray(col, dtype=np.float64) / self.size_px,
                             np.asarray(row, dtype=np.float64) / self.size_px)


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


def landmark_map(polygons_xy: Iterable[Sequence[Sequence[float]]], frame: NavFrame, size: int | None = None) -> np.ndarray:
    """Rasterise landmark polygons (xy_map) into a (size, size) float32 mask of the navigation frame."""
    if size is not None and size != frame.size_px:
        frame = NavFrame(frame.x_min, frame.y_max, frame.size_m, int(size))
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
    return np.array([(x_m + fx * f + lx * l, y_m + fy * f + ly * l)
                     for f, l in ((a, a), (a, -a), (-a, -a), (-a, a))], dtype=np.float64)


class NavigationMap:
    """View / explored / landmark channels of one episode, updated from poses."""

    def __init__(self, frame: NavFrame, ground_level_m: float,
                 landmark_polygons_xy: Iterable[Sequence[Sequence[float]]] = ()):
        self.frame = frame
        self.ground_level_m = float(ground_level_m)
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

    def explored_fraction(self) -> float:
        return float(self.explored.mean())
