"""A hand-made tiny CityNav data root in the official layout, built fresh for the tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile

from hett_uav.citynav.mapinfo import MapBounds, write_bounds_csv
from hett_uav.citynav.raster import write_rgb_png

RES = 0.1
MAP_A, MAP_B = "testville_block_1", "testville_block_2"
X_MIN, Y_MAX, SIZE_PX, GROUND = 1000.0, 2080.0, 800, 10.0  # map A: x 1000..1080, y 2000..2080
B_X_MIN, B_Y_MAX = -40.0, 40.0  # map B: x -40..40, y -40..40 (placement only in bounds.csv)

# landmark polygons (xy_map) of map A
MERTON = [[1010.0, 2060.0], [1030.0, 2060.0], [1030.0, 2075.0], [1010.0, 2075.0]]
MERTON_SMALL = [[1070.0, 2070.0], [1072.0, 2070.0], [1072.0, 2072.0]]
ONE_STOP = [[1040.0, 2005.0], [1075.0, 2005.0], [1075.0, 2030.0], [1040.0, 2030.0]]
CAR_XY = (1060.0, 2015.0)


def write_gdal_tif(path: Path, height: np.ndarray, x_min: float, y_max: float, res: float,
                   nodata: float = -9999.0) -> None:
    """A float64 height GeoTIFF with the tags GDAL writes (pixel scale, tiepoint, geokeys, nodata)."""
    geokeys = (1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3076, 0, 1, 9001)
    tags = [(33550, "d", 3, (res, res, 0.0), False), (33922, "d", 6, (0.0, 0.0, 0.0, x_min, y_max, 0.0), False),
            (34735, "H", len(geokeys), geokeys, False), (42113, "s", 0, f"{nodata:g}", False)]
    path.parent.mkdir(parents=True, exist_ok=True)
    tifffile.imwrite(path, np.where(np.isnan(height), nodata, height).astype(np.float64),
                     photometric="minisblack", extratags=tags)


def _obj(map_name, oid, name, otype, pos, contour, descriptions=()):
    return {"map_name": map_name, "id": oid, "name": name, "object_type": otype, "position": list(pos),
            "dimension": [4.0, 2.0, 1.5], "descriptions": list(descriptions), "contour": contour}


def _episode(oid, ann, text, traj, marker, target, split, dist_marker=4.0, block="1"):
    return {"area": "testville", "block": block, "object_ids": [oid], "ann_ids": [ann], "descriptions": [text],
            "trajectory": traj, "marker_positions": [marker], "target_positions": [target], "total_score": 1.0,
            "dist_marker_to_target": dist_marker, "split": split}


INSTRUCTIONS = [
    # (ann, original text, original phrases, refined text, refined phrases, expected audit kind)
    (0, "The red car in the One Stop parking lot.", ["One Stop"],
     "The red car in the One Stop parking lot.", ["One Stop"], None),
    (1, "The red car south of Merton Hall, in the One Stop car park.", [],
     "The red car south of Merton Hall, in the One Stop car park.", ["Merton Hall", "One Stop"], "missing"),
    (2, "A red car parked at One Stop.", ["One Stpo"],
     "A red car parked at One Stop.", ["One Stop"], "minor"),
    (3, "The red car in the One Stop parking lot.", ["Merton Hall"],
     "The red car in the One Stop parking lot.", ["One Stop"], "major"),
    (4, "The red car in the parking lot.", ["parking lot"],
     "The red car in the One Stop parking lot.", ["One Stop"], "deletion"),
    (5, "The red car at the Onee Stop parking.", ["One Stop"],
     "The red car at the One Stop parking.", ["One Stop"], "minor"),
]


def build_root(root: Path) -> Path:
    """Write the tiny root; returns its path."""
    rgbd = root / "rgbd"
    # map A: grey ground, a bright building (Merton Hall) 20 m tall, a dark parking lot, one red car
    rgb = np.full((SIZE_PX, SIZE_PX, 3), 90, np.uint8)
    height = np.full((SIZE_PX, SIZE_PX), GROUND, np.float64)

    def box(x0, y0, x1, y1):
        return (slice(int((Y_MAX - y1) / RES), int((Y_MAX - y0) / RES)),
                slice(int((x0 - X_MIN) / RES), int((x1 - X_MIN) / RES)))

    rgb[box(1010, 2060, 1030, 2075)] = (230, 230, 230)
    height[box(1010, 2060, 1030, 2075)] = GROUND + 20.0
    rgb[box(1040, 2005, 1075, 2030)] = (40, 40, 40)
    rgb[box(1058, 2014, 1062, 2016)] = (220, 20, 20)
    height[box(1058, 2014, 1062, 2016)] = GROUND + 1.5
    height[:20, :20] = np.nan  # an empty corner
    write_rgb_png(rgbd / f"{MAP_A}.png", rgb)
    write_gdal_tif(rgbd / f"{MAP_A}.tif", height, X_MIN, Y_MAX, RES)
    # map B: no GeoTIFF transform at all (placement from bounds.csv)
    write_rgb_png(rgbd / f"{MAP_B}.png", np.full((800, 800, 3), 120, np.uint8))
    tifffile.imwrite(rgbd / f"{MAP_B}.tif", np.full((800, 800), 3.0, np.float32))
    write_bounds_csv(rgbd / "bounds.csv", {
        MAP_A: MapBounds(MAP_A, X_MIN, Y_MAX - 80, X_MIN + 80, Y_MAX, SIZE_PX, SIZE_PX, GROUND),
        MAP_B: MapBounds(MAP_B, B_X_MIN, B_Y_MAX - 80, B_X_MIN + 80, B_Y_MAX, 800, 800, 3.0),
    })

    car_desc = [t[1] for t in INSTRUCTIONS]
    objects = {MAP_A: {
        "1": _obj(MAP_A, 1, "Merton Hall", "Building", (1020.0, 2067.5, GROUND + 10), MERTON),
        "2": _obj(MAP_A, 2, "Merton Hall", "Building", (1071.0, 2071.0, GROUND + 3), MERTON_SMALL),
        "3": _obj(MAP_A, 3, "One Stop", "Parking", (1057.5, 2017.5, GROUND), ONE_STOP),
        "7": _obj(MAP_A, 7, "", "Car", (CAR_XY[0], CAR_XY[1], GROUND + 0.75),
                  [[1058.0, 2014.0], [1062.0, 2014.0], [1062.0, 2016.0], [1058.0, 2016.0]], car_desc),
    }, MAP_B: {
        "1": _obj(MAP_B, 1, "Old Tower", "Building", (0.0, 0.0, 20.0), [[-5, -5], [5, -5], [5, 5], [-5, 5]]),
    }}
    (root / "cityrefer").mkdir(parents=True)
    (root / "cityrefer" / "objects.json").write_text(json.dumps(objects))

    def descs(i):
        return {MAP_A: {"7": [{"target": "red car", "landmarks": t[i], "surroundings": ["parking lot"]}
                              for t in INSTRUCTIONS]}}

    (root / "cityrefer" / "processed_descriptions.json").write_text(json.dumps(descs(2)))
    (root / "processed_citynav").mkdir()
    (root / "processed_citynav" / "processed_descriptions.json").write_text(json.dumps(descs(4)))

    z = GROUND + 45.0
    start = [1005.0, 2075.0, z]
    traj5 = [start + [0.0, 0.0], [1040.0, 2040.0, z, -0.78, 0.0], [1058.0, 2018.0, z, -0.9, 0.0]]
    traj6 = [start + [1.0, 0.0, 0.0], [1040.0, 2040.0, z, 1.0, -1.0, 0.0], [1058.0, 2018.0, z, 0.6, -0.8, 0.0]]
    marker = [1059.0, 2016.0, GROUND + 2]
    target = [CAR_XY[0], CAR_XY[1], GROUND + 0.75]
    for folder, ti in (("citynav", 1), ("processed_citynav", 3)):
        (root / folder).mkdir(exist_ok=True)
        train = [_episode(7, t[0], t[ti], traj5 if t[0] % 2 == 0 else traj6, marker, target, "train_seen")
                 for t in INSTRUCTIONS]
        if folder == "processed_citynav":
            # the refined annotations drop the deletions
            train = [e for e, t in zip(train, INSTRUCTIONS, strict=True) if t[5] != "deletion"]
        (root / folder / "citynav_train_seen.json").write_text(json.dumps(train))
        val = [_episode(7, 0, INSTRUCTIONS[0][ti], traj5, marker, target, "val_seen"),
               _episode(7, 2, INSTRUCTIONS[2][ti], traj6, marker, target, "val_seen"),
               _episode(7, 5, INSTRUCTIONS[5][ti], traj5, marker, target, "val_seen")]
        (root / folder / "citynav_val_seen.json").write_text(json.dumps(val))
        for d, part in zip(("easy", "medium", "hard"), ([val[0]], [val[1]], [val[2]]), strict=True):
            (root / folder / f"citynav_val_seen_{d}.json").write_text(json.dumps(part))
    errors = [{"split": "train_seen", "map": MAP_A, "object_id": 7, "ann_id": t[0], "kind": t[5]}
              for t in INSTRUCTIONS if t[5]]
    errors += [{"split": "val_seen", "map": MAP_A, "object_id": 7, "ann_id": a, "kind": "minor"} for a in (2, 5)]
    errors.append({"split": "train_seen", "map": MAP_A, "object_id": 7, "ann_id": 0, "kind": "minor"})  # a miss
    (root / "synth_errors.json").write_text(json.dumps(errors))
    return root


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    return build_root(tmp_path_factory.mktemp("citynav") / "root")
