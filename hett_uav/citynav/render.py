"""The crop renderer: what a nadir camera with a 90 deg field of view sees, with CityNav's conventions.

The footprint is a square centred on (x, y), rotated by yaw, of half-side A = z - ground_level (metres).
Image top = heading, image left = the agent's left. RGB is 224 x 224 uint8; depth is 256 x 256 float32
metres, z - surface height, and 0 outside the raster or over empty cells. Sampling uses a pyramid of the
map so that a 100 m footprint does not alias: RGB is area-averaged, heights keep the per-cell maximum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from hett_uav.citynav.raster import MapRaster

RGB_SIZE = 224
DEPTH_SIZE = 256
MIN_HALF_SIDE_M = 1.0
_EMPTY = -1.0e9


@dataclass
class Observation:
    """One camera frame: RGB (224, 224, 3) uint8 and depth_m (256, 256) float32."""

    rgb: np.ndarray
    depth_m: np.ndarray


def _max_pool2(a: np.ndarray) -> np.ndarray:
    """2 x 2 max pooling (an odd last row / column dropped), as two elementwise maxima of strided views."""
    h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
    b = a[:h, :w]
    return np.maximum(np.maximum(b[0::2, 0::2], b[0::2, 1::2]), np.maximum(b[1::2, 0::2], b[1::2, 1::2]))


def build_pyramid(raster: MapRaster, levels: int = 5) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The renderer's pyramid of a raster: RGB halved by area averaging, heights (empty cells -1e9) by
    the maximum of each 2 x 2 block; level 0 is full resolution, levels stop below 64 px."""
    rgb = np.ascontiguousarray(raster.rgb)
    height = np.where(np.isnan(raster.height_m), _EMPTY, raster.height_m).astype(np.float32)
    rgbs, heights = [rgb], [height]
    for _ in range(levels - 1):
        if min(rgb.shape[:2]) < 64:
            break
        rgb = cv2.resize(rgb, (rgb.shape[1] // 2, rgb.shape[0] // 2), interpolation=cv2.INTER_AREA)
        height = _max_pool2(height)
        rgbs.append(rgb)
        heights.append(height)
    return rgbs, heights


class Renderer:
    """Renders observations from one map raster; build once per map (it keeps a small pyramid).
    `pyramid`: one `build_pyramid` made earlier for this raster (hett_uav.citynav.decoded keeps them)."""

    def __init__(self, raster: MapRaster, levels: int = 5,
                 pyramid: tuple[list[np.ndarray], list[np.ndarray]] | None = None):
        self.raster = raster
        self._rgb, self._height = pyramid if pyramid is not None else build_pyramid(raster, levels)

    def _matrix(self, x: float, y: float, half_m: float, yaw_rad: float, size: int, level: int) -> np.ndarray:
        """Affine matrix taking output pixel (u, v) to source pixel (col, row) at a pyramid level."""
        r = self.raster
        res = r.res_m * (2 ** level)
        s = 2.0 * half_m / size
        c, sn = math.cos(yaw_rad), math.sin(yaw_rad)
        # world point of pixel (u, v): centre + forward * (A - (v + .5) s) + right * (-A + (u + .5) s)
        wx0 = x + c * (half_m - 0.5 * s) + sn * (-half_m + 0.5 * s)
        wy0 = y + sn * (half_m - 0.5 * s) - c * (-half_m + 0.5 * s)
        return np.array(
            [
                [s * sn / res, -s * c / res, (wx0 - r.x_min) / res - 0.5],
                [s * c / res, s * sn / res, (r.y_max - wy0) / res - 0.5],
            ],
            dtype=np.float64,
        )

    def _level(self, half_m: float, size: int) -> int:
        step_px = 2.0 * half_m / size / self.raster.res_m
        level = int(math.floor(math.log2(max(step_px, 1.0))))
        return min(level, len(self._rgb) - 1)

    def render(self, x: float, y: float, z: float, yaw_rad: float) -> Observation:
        """Render the view from xy_map position (x, y), absolute altitude z, heading yaw_rad (CCW from east)."""
        half_m = max(float(z) - self.raster.ground_level_m, MIN_HALF_SIDE_M)
        lv = self._level(half_m, RGB_SIZE)
        rgb = cv2.warpAffine(
            self._rgb[lv], self._matrix(x, y, half_m, yaw_rad, RGB_SIZE, lv), (RGB_SIZE, RGB_SIZE),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0),
        )
        lv = self._level(half_m, DEPTH_SIZE)
        h = cv2.warpAffine(
            self._height[lv], self._matrix(x, y, half_m, yaw_rad, DEPTH_SIZE, lv), (DEPTH_SIZE, DEPTH_SIZE),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=_EMPTY,
        )
        depth = np.where(h > _EMPTY / 2, np.float32(z) - h, np.float32(0.0)).astype(np.float32)
        return Observation(rgb=rgb, depth_m=depth)
