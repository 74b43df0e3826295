"""A tiny CityNav data root for the onboard tests (the built-in city may not be generated yet):
one 240 m x 240 m map with four named buildings painted on a flat ground."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

from hett_uav.citynav.formats import CityObject, save_objects
from hett_uav.citynav.mapinfo import MapBounds, write_bounds_csv
from hett_uav.citynav.raster import write_rgb_png

MAP = "tinytown_block_1"
X_MIN, Y_MIN, SIZE_M, GROUND_M = 1000.0, 2000.0, 240.0, 12.0
BUILDINGS = {  # id: (name, x0, y0, x1, y1, height above ground)
    1: ("Merton Hall", 1160.0, 2160.0, 1190.0, 2190.0, 15.0),
    2: ("Saint Aldate Church", 1030.0, 2170.0, 1060.0, 2200.0, 20.0),
    3: ("Royal Oak Tavern", 1170.0, 2030.0, 1200.0, 2060.0, 8.0),
    4: ("Merton Road Garage", 1040.0, 2040.0, 1060.0, 2060.0, 5.0),
}
START = (1120.0, 2120.0, 0.0)


def make_tiny_city(root: str | Path) -> Path:
    root = Path(root)
    n = int(SIZE_M / 0.1)
    rgb = np.full((n, n, 3), (90, 110, 80), np.uint8)
    height = np.full((n, n), GROUND_M, np.float32)
    y_max = Y_MIN + SIZE_M
    objs = {}
    for oid, (name, x0, y0, x1, y1, h) in BUILDINGS.items():
        c0, c1 = int((x0 - X_MIN) / 0.1), int((x1 - X_MIN) / 0.1)
        r0, r1 = int((y_max - y1) / 0.1), int((y_max - y0) / 0.1)
        rgb[r0:r1, c0:c1] = (40 * oid, 200 - 30 * oid, 120)
        height[r0:r1, c0:c1] = GROUND_M + h
        objs[oid] = CityObject(MAP, oid, name, "Building", [(x0 + x1) / 2, (y0 + y1) / 2, GROUND_M + h],
                               [x1 - x0, y1 - y0, h], [f"the {name}"], [[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    objs[9] = CityObject(MAP, 9, "", "Car", [1100.0, 2100.0, GROUND_M], [4.0, 2.0, 1.5], [],
                         [[1098, 2099], [1102, 2099], [1102, 2101], [1098, 2101]])
    (root / "rgbd").mkdir(parents=True, exist_ok=True)
    write_rgb_png(root / "rgbd" / f"{MAP}.png", rgb)
    # a plain TIFF (no GeoTIFF tags): placement comes from bounds.csv
    tifffile.imwrite(root / "rgbd" / f"{MAP}.tif", height, photometric="minisblack")
    write_bounds_csv(root / "rgbd" / "bounds.csv", {MAP: MapBounds(MAP, X_MIN, Y_MIN, X_MIN + SIZE_M, y_max, n, n,
                                                                    GROUND_M)})
    save_objects(root / "cityrefer" / "objects.json", {MAP: objs})
    return root


if __name__ == "__main__":
    import sys

    print(make_tiny_city(sys.argv[1]))
