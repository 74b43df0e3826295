"""Map rasters: the orthophoto (`rgbd/{map}.png`) and the float height GeoTIFF (`rgbd/{map}.tif`)."""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import tifffile

from hett_uav.citynav.layout import DataRoot
from hett_uav.citynav.mapinfo import RES_M, MapBounds, read_bounds_csv, real_map_table
from hett_uav.errors import FormatError
from hett_uav.io import atomic_write

_PIXEL_SCALE, _TIEPOINT, _TRANSFORM, _GEOKEYS, _NODATA = 33550, 33922, 34264, 34735, 42113
_GT_RASTER_TYPE, _PIXEL_IS_POINT = 1025, 2


@dataclass
class GridTransform:
    """North-up grid placement: the top-left pixel edge and the pixel size."""

    x_min: float
    y_max: float
    res_m: float


@dataclass
class MapRaster:
    """One map: RGB orthophoto and height raster on the same north-up 0.1 m grid (row 0 at y_max)."""

    name: str
    rgb: np.ndarray  # (H, W, 3) uint8, RGB order
    height_m: np.ndarray  # (H, W) float32, NaN where empty
    x_min: float
    y_max: float
    res_m: float = RES_M
    ground_level_m: float = 0.0
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3 or self.rgb.dtype != np.uint8:
            raise ValueError(f"map {self.name}: rgb must be (H, W, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}")
        if self.height_m.shape != self.rgb.shape[:2]:
            raise ValueError(
                f"map {self.name}: height raster {self.height_m.shape} does not match rgb {self.rgb.shape[:2]}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        return self.rgb.shape[:2]

    @property
    def x_max(self) -> float:
        return self.x_min + self.shape[1] * self.res_m

    @property
    def y_min(self) -> float:
        return self.y_max - self.shape[0] * self.res_m

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) in xy_map."""
        return (self.x_min, self.y_min, self.x_max, self.y_max)

    @property
    def centre_xy(self) -> tuple[float, float]:
        return (0.5 * (self.x_min + self.x_max), 0.5 * (self.y_min + self.y_max))

    def xy_to_rc(self, x_m, y_m):
        """xy_map -> fractional (row, col) of pixel centres."""
        return ((self.y_max - np.asarray(y_m)) / self.res_m - 0.5, (np.asarray(x_m) - self.x_min) / self.res_m - 0.5)

    def contains_xy(self, x_m: float, y_m: float, margin_m: float = 0.0) -> bool:
        return (self.x_min - margin_m <= x_m <= self.x_max + margin_m) and (
            self.y_min - margin_m <= y_m <= self.y_max + margin_m
        )

    def height_at(self, x_m: float, y_m: float) -> float:
        """Surface height (max z) under a point; the ground level where empty or outside."""
        r, c = self.xy_to_rc(x_m, y_m)
        r, c = int(round(float(r))), int(round(float(c)))
        if 0 <= r < self.shape[0] and 0 <= c < self.shape[1]:
            h = float(self.height_m[r, c])
            if not math.isnan(h):
                return h
        return self.ground_level_m

    def bounds_record(self) -> MapBounds:
        return MapBounds(
            self.name, self.x_min, self.y_min, self.x_max, self.y_max, self.shape[1], self.shape[0], self.ground_level_m
        )


def write_height_tif(path: str | Path, height_m: np.ndarray, x_min: float, y_max: float, res_m: float = RES_M,
                     dtype=np.float32, nodata: float = -9999.0, compress: bool = True) -> None:
    """Write a float height GeoTIFF with the tags GDAL writes (pixel scale, tiepoint, geokeys, nodata)."""
    arr = np.where(np.isnan(height_m), nodata, height_m).astype(dtype)
    geokeys = (1, 1, 0, 4,  # version 1.1.0, 4 keys
               1024, 0, 1, 1,  # GTModelType = projected
               1025, 0, 1, 1,  # GTRasterType = PixelIsArea
               3072, 0, 1, 32767,  # ProjectedCSType = user-defined (CityNav has no georeference)
               3076, 0, 1, 9001)  # ProjLinearUnits = metre
    extratags = [
        (_PIXEL_SCALE, "d", 3, (res_m, res_m, 0.0), False),
        (_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, x_min, y_max, 0.0), False),
        (_GEOKEYS, "H", len(geokeys), geokeys, False),
        (_NODATA, "s", 0, f"{nodata:g}", False),
    ]
    kwargs = {"compression": "zlib", "compressionargs": {"level": 1}} if compress else {}
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, photometric="minisblack", extratags=extratags, **kwargs)
    with atomic_write(path, "wb") as f:
        f.write(buf.getbuffer())


def read_height_tif(path: str | Path) -> tuple[np.ndarray, GridTransform | None]:
    """Read a height GeoTIFF: float32 metres with NaN for nodata, and its own transform if it has one."""
    path = Path(path)
    try:
        with tifffile.TiffFile(path) as tf:
            page = tf.pages[0]
            arr = page.asarray()
            tags = page.tags
            transform = _transform_from_tags(tags)
            nodata = tags.get(_NODATA)
            nodata_value = _parse_nodata(nodata.value) if nodata is not None else None
    except OSError as exc:
        raise FormatError(path, None, None, f"unreadable GeoTIFF: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a corrupt file fails inside any codec (zlib.error, ...)
        raise FormatError(path, None, None, f"corrupt GeoTIFF ({type(exc).__name__}: {exc})") from None
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise FormatError(path, None, None, f"height raster must be 2-D, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
        raise FormatError(path, None, None, f"height raster has non-numeric type {arr.dtype}")
    out = arr.astype(np.float32)
    if nodata_value is not None and not math.isnan(nodata_value):
        out[arr == nodata_value] = np.nan
    out[~np.isfinite(out)] = np.nan
    return out, transform


def _parse_nodata(value) -> float | None:
    if isinstance(value, bytes):
        value = value.decode("ascii", "ignore")
    try:
        return float(str(value).strip().strip("\x00"))
    except ValueError:
        return None


def _transform_from_tags(tags) -> GridTransform | None:
    scale, tie, matrix = tags.get(_PIXEL_SCALE), tags.get(_TIEPOINT), tags.get(_TRANSFORM)
    point = False
    keys = tags.get(_GEOKEYS)
    if keys is not None:
        k = list(keys.value)
        for i in range(4, len(k) - 3, 4):
            if k[i] == _GT_RASTER_TYPE and k[i + 1] == 0:
                point = k[i + 3] == _PIXEL_IS_POINT
    if scale is not None and tie is not None:
        sx, sy = float(scale.value[0]), float(scale.value[1])
        i, j, _, x, y, _ = (float(v) for v in tie.value[:6])
        x_min, y_max = x - i * sx, y + j * sy
    elif matrix is not None:
        m = [float(v) for v in matrix.value]
        sx, sy, x_min, y_max = m[0], -m[5], m[3], m[7]
        if m[1] != 0.0 or m[4] != 0.0:
            raise ValueError("rotated GeoTIFF transforms are not supported")
    else:
        return None
    if abs(sx - sy) > 1e-9 * max(1.0, abs(sx)) or sx <= 0:
        raise ValueError(f"pixels must be square and positive, got {sx} x {sy}")
    if point:
        x_min, y_max = x_min - 0.5 * sx, y_max + 0.5 * sy
    return GridTransform(x_min, y_max, sx)


def read_rgb_png(path: str | Path) -> np.ndarray:
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FormatError(path, None, None, "unreadable PNG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_rgb_png(path: str | Path, rgb: np.ndarray, compression: int = 3) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise OSError(f"could not encode {path}")
    with atomic_write(path, "wb") as f:
        f.write(buf.tobytes())


def map_bounds_for(root: DataRoot, name: str) -> MapBounds | None:
    """The bounds record for a map: the root's own `rgbd/bounds.csv` first, then the published table."""
    if root.bounds_path.exists():
        table = read_bounds_csv(root.bounds_path)
        if name in table:
            return table[name]
    return real_map_table().get(name)


def load_map(root: str | Path | DataRoot, name: str) -> MapRaster:
    """Load one map's rasters; placement from the GeoTIFF's own transform, else the bounds table."""
    root = root if isinstance(root, DataRoot) else DataRoot(root)
    root.require_map(name)
    rgb = read_rgb_png(root.rgb_path(name))
    height, transform = read_height_tif(root.height_path(name))
    if height.shape != rgb.shape[:2]:
        raise FormatError(root.height_path(name), None, None,
                          f"height raster {height.shape} does not match {name}.png {rgb.shape[:2]}")
    bounds = map_bounds_for(root, name)
    if transform is None:
        if bounds is None:
            raise FormatError(root.height_path(name), None, None,
                              "no GeoTIFF transform and the map is not in any bounds table")
        transform = GridTransform(bounds.x_min, bounds.y_max, RES_M)
    if bounds is not None:
        ground = bounds.ground_level_m
    else:
        ground = float(np.nanmin(height)) if np.isfinite(height).any() else 0.0
    return MapRaster(name, rgb, height, transform.x_min, transform.y_max, transform.res_m, ground)


def save_map(root: str | Path | DataRoot, raster: MapRaster, dtype=np.float32) -> None:
    """Write `rgbd/{name}.png` and `rgbd/{name}.tif` (each atomically)."""
    root = root if isinstance(root, DataRoot) else DataRoot(root)
    write_rgb_png(root.rgb_path(raster.name), raster.rgb)
    write_height_tif(root.height_path(raster.name), raster.height_m, raster.x_min, raster.y_max, raster.res_m, dtype)
