"""CityNav files, read and written exactly: episodes, `objects.json`, `processed_descriptions.json`.

Every reader validates each record and raises FormatError naming the file, the record index and the
field. Writers produce files the official loaders accept (the same keys, the same nesting).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hett_uav.citynav.mapinfo import map_name
from hett_uav.errors import FormatError, UnknownMapError
from hett_uav.io import write_json

OBJECT_TYPES = ("Building", "Car", "Ground", "Parking")
EPISODE_KEYS = (
    "area", "block", "object_ids", "ann_ids", "descriptions", "trajectory", "marker_positions",
    "target_positions", "total_score", "dist_marker_to_target", "split",
)
OPTIONAL_EPISODE_KEYS = ("dist_start_to_target",)


def pose_xyz_yaw(pose: list[float]) -> tuple[float, float, float, float]:
    """A trajectory pose in either form -> (x, y, z, yaw_rad).

    5 floats: (x, y, z, yaw, pitch); 6 floats: (x, y, z, dx, dy, dz) with yaw = atan2(dy, dx).
    """
    if len(pose) == 5:
        return float(pose[0]), float(pose[1]), float(pose[2]), float(pose[3])
    if len(pose) == 6:
        return float(pose[0]), float(pose[1]), float(pose[2]), math.atan2(float(pose[4]), float(pose[3]))
    raise ValueError(f"a pose has 5 or 6 floats, got {len(pose)}")


@dataclass
class Episode:
    """One CityNav episode record (the official keys), plus derived accessors."""

    area: str
    block: str | int
    object_ids: list[int]
    ann_ids: list[int]
    descriptions: list[str]
    trajectory: list[list[float]]
    marker_positions: list[list[float]]
    target_positions: list[list[float]]
    total_score: float
    dist_marker_to_target: float
    split: str
    dist_start_to_target: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def map_name(self) -> str:
        return map_name(self.area, self.block)

    @property
    def object_id(self) -> int:
        return int(self.object_ids[0])

    @property
    def description_index(self) -> int:
        return int(self.ann_ids[0])

    @property
    def episode_id(self) -> tuple[str, int, int]:
        return (self.map_name, self.object_id, self.description_index)

    @property
    def instruction(self) -> str:
        return self.descriptions[0] if self.descriptions else ""

    @property
    def target_xyz(self) -> tuple[float, float, float]:
        t = self.target_positions[-1]
        return float(t[0]), float(t[1]), float(t[2])

    @property
    def target_xy(self) -> tuple[float, float]:
        t = self.target_positions[-1]
        return float(t[0]), float(t[1])

    @property
    def final_marker_xyz(self) -> tuple[float, float, float]:
        m = self.marker_positions[-1]
        return float(m[0]), float(m[1]), float(m[2])

    def start_pose(self) -> tuple[float, float, float, float]:
        """(x, y, z, yaw_rad) of the first trajectory pose."""
        return pose_xyz_yaw(self.trajectory[0])

    def poses(self) -> list[tuple[float, float, float, float]]:
        return [pose_xyz_yaw(p) for p in self.trajectory]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {k: getattr(self, k) for k in EPISODE_KEYS}
        if self.dist_start_to_target is not None:
            out["dist_start_to_target"] = self.dist_start_to_target
        out.update(self.extra)
        return out


@dataclass
class CityObject:
    """One entry of `objects.json`; only landmarks have a non-empty name."""

    map_name: str
    id: int
    name: str
    object_type: str
    position: list[float]
    dimension: list[float]
    descriptions: list[str]
    contour: list[list[float]]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def is_landmark(self) -> bool:
        return bool(self.name)

    def to_json(self) -> dict[str, Any]:
        out = {
            "map_name": self.map_name, "id": self.id, "name": self.name, "object_type": self.object_type,
            "position": self.position, "dimension": self.dimension, "descriptions": self.descriptions,
            "contour": self.contour,
        }
        out.update(self.extra)
        return out


@dataclass
class Description:
    """Phrases extracted from one description: the target, the landmarks it names, its surroundings."""

    target: str
    landmarks: list[str]
    surroundings: list[str]

    def to_json(self) -> dict[str, Any]:
        return {"target": self.target, "landmarks": self.landmarks, "surroundings": self.surroundings}


# -- validation helpers ----------------------------------------------------------------------------------

class _Checker:
    def __init__(self, path: Path, index: object):
        self.path, self.index = path, index

    def fail(self, fld: str | None, problem: str):
        raise FormatError(self.path, self.index, fld, problem)

    def get(self, rec: dict, key: str):
        if key not in rec:
            self.fail(key, "missing")
        return rec[key]

    def number(self, value, fld: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(fld, f"expected a number, got {type(value).__name__}")
        if not math.isfinite(value):
            self.fail(fld, f"expected a finite number, got {value}")
        return value

    def int_list(self, value, fld: str, nonempty: bool = True) -> list[int]:
        if not isinstance(value, list) or (nonempty and not value):
            self.fail(fld, "expected a non-empty list of integers")
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int):
                self.fail(fld, f"expected integers, got {v!r}")
        return value

    def str_list(self, value, fld: str) -> list[str]:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            self.fail(fld, "expected a list of strings")
        return value

    def vectors(self, value, fld: str, lengths: tuple[int, ...], nonempty: bool = True) -> list[list[float]]:
        if not isinstance(value, list) or (nonempty and not value):
            self.fail(fld, "expected a non-empty list")
        for j, v in enumerate(value):
            if not isinstance(v, list) or len(v) not in lengths:
                want = " or ".join(str(n) for n in lengths)
                self.fail(f"{fld}[{j}]", f"expected {want} numbers, got {v!r:.60}")
            for x in v:
                self.number(x, f"{fld}[{j}]")
        return value


def read_json_file(path: str | Path):
    """A JSON file, parsed; FormatError naming the file if it is missing or not JSON."""
    return _read_json(Path(path))


def _read_json(path: Path):
    path = Path(path)
    if not path.exists():
        raise FormatError(path, None, None, "file does not exist")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise FormatError(path, None, None,
                          f"not valid JSON (line {exc.lineno}, column {exc.colno}): {exc.msg}") from None
    except UnicodeDecodeError as exc:
        raise FormatError(path, None, None, f"not UTF-8 text: {exc}") from None


def episode_from_json(rec: Any, path: Path, index: int) -> Episode:
    c = _Checker(path, index)
    if not isinstance(rec, dict):
        c.fail(None, f"expected an object, got {type(rec).__name__}")
    area = c.get(rec, "area")
    if not isinstance(area, str) or not area:
        c.fail("area", "expected a non-empty string")
    block = c.get(rec, "block")
    if isinstance(block, bool) or not isinstance(block, (str, int)) or str(block) == "":
        c.fail("block", "expected a string or integer")
    descriptions = c.str_list(c.get(rec, "descriptions"), "descriptions")
    trajectory = c.vectors(c.get(rec, "trajectory"), "trajectory", (5, 6))
    markers = c.vectors(c.get(rec, "marker_positions"), "marker_positions", (3,))
    targets = c.vectors(c.get(rec, "target_positions"), "target_positions", (3,))
    split = c.get(rec, "split")
    if not isinstance(split, str):
        c.fail("split", "expected a string")
    extra = {k: v for k, v in rec.items() if k not in EPISODE_KEYS and k not in OPTIONAL_EPISODE_KEYS}
    dst = rec.get("dist_start_to_target")
    if dst is not None:
        c.number(dst, "dist_start_to_target")
    return Episode(
        area=area, block=block,
        object_ids=c.int_list(c.get(rec, "object_ids"), "object_ids"),
        ann_ids=c.int_list(c.get(rec, "ann_ids"), "ann_ids"),
        descriptions=descriptions, trajectory=trajectory, marker_positions=markers, target_positions=targets,
        total_score=c.number(c.get(rec, "total_score"), "total_score"),
        dist_marker_to_target=c.number(c.get(rec, "dist_marker_to_target"), "dist_marker_to_target"),
        split=split, dist_start_to_target=dst, extra=extra,
    )


def load_episodes(path: str | Path) -> list[Episode]:
    """Read one episode file (a JSON list of records)."""
    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, list):
        raise FormatError(path, None, None, f"expected a JSON list of episodes, got {type(data).__name__}")
    return [episode_from_json(rec, path, i) for i, rec in enumerate(data)]


def save_episodes(path: str | Path, episodes: list[Episode]) -> None:
    write_json(path, [e.to_json() for e in episodes])


def object_from_json(rec: Any, path: Path, index: str) -> CityObject:
    c = _Checker(path, index)
    if not isinstance(rec, dict):
        c.fail(None, f"expected an object, got {type(rec).__name__}")
    oid = c.get(rec, "id")
    if isinstance(oid, bool) or not isinstance(oid, int):
        c.fail("id", "expected an integer")
    otype = c.get(rec, "object_type")
    if otype not in OBJECT_TYPES:
        c.fail("object_type", f"expected one of {', '.join(OBJECT_TYPES)}, got {otype!r}")
    name = c.get(rec, "name")
    if name is None:
        name = ""
    if not isinstance(name, str):
        c.fail("name", "expected a string")
    position = c.get(rec, "position")
    c.vectors([position], "position", (3,))
    dimension = c.get(rec, "dimension")
    c.vectors([dimension], "dimension", (3,))
    contour = c.get(rec, "contour")
    if not isinstance(contour, list):
        c.fail("contour", "expected a list of [x, y] points")
    if contour:
        c.vectors(contour, "contour", (2, 3))
    known = {"map_name", "id", "name", "object_type", "position", "dimension", "descriptions", "contour"}
    return CityObject(
        map_name=str(c.get(rec, "map_name")), id=oid, name=name, object_type=otype, position=position,
        dimension=dimension, descriptions=c.str_list(rec.get("descriptions", []), "descriptions"),
        contour=[list(p[:2]) for p in contour], extra={k: v for k, v in rec.items() if k not in known},
    )


def load_objects(path: str | Path) -> dict[str, dict[int, CityObject]]:
    """Read `objects.json`: {map_name: {object_id: CityObject}}, every record checked (one map's:
    `load_map_objects`, a third of a second less per process on the built-in city)."""
    path = Path(path)
    return objects_from_json(_read_json(path), path)


def load_map_objects(path: str | Path, map_name: str) -> dict[int, CityObject]:
    """One map's objects of `objects.json`, only its records checked; UnknownMapError naming the map
    when the file has no entry for it (an entry with no objects gives an empty dict)."""
    path = Path(path)
    return map_objects_from_json(_read_json(path), path, map_name)


def map_objects_from_json(data: Any, path: str | Path, map_name: str) -> dict[int, CityObject]:
    """`load_map_objects` on an already parsed `objects.json` (`path` names it in errors)."""
    objects = objects_from_json(data, path, only_map=map_name)
    if map_name not in objects:
        raise no_entry_error(path, map_name)
    return objects[map_name]


def no_entry_error(path: str | Path, map_name: str) -> UnknownMapError:
    """The refusal of a map that `objects.json` (at `path`) has no entry for."""
    return UnknownMapError(f"map {map_name!r} has no entry in {path}")


def objects_from_json(data: Any, path: str | Path, only_map: str | None = None) -> dict[str, dict[int, CityObject]]:
    """`load_objects` on an already parsed `objects.json` (`path` names it in errors); with `only_map`,
    only that map's records are checked and returned."""
    path = Path(path)
    if not isinstance(data, dict):
        raise FormatError(path, None, None, "expected an object keyed by map name")
    out: dict[str, dict[int, CityObject]] = {}
    for mname, objs in data.items():
        if only_map is not None and mname != only_map:
            continue
        if not isinstance(objs, dict):
            raise FormatError(path, mname, None, "expected an object keyed by object id")
        per_map = {}
        for key, rec in objs.items():
            obj = object_from_json(rec, path, f"{mname}/{key}")
            if str(obj.id) != str(key):
                raise FormatError(path, f"{mname}/{key}", "id", f"id {obj.id} does not match its key {key!r}")
            per_map[obj.id] = obj
        out[mname] = per_map
    return out


def save_objects(path: str | Path, objects: dict[str, dict[int, CityObject]]) -> None:
    write_json(path, {m: {str(i): o.to_json() for i, o in objs.items()} for m, objs in objects.items()})


def load_descriptions(path: str | Path) -> dict[str, dict[int, list[Description]]]:
    """Read `processed_descriptions.json`: {map_name: {object_id: [Description per description index]}}."""
    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, dict):
        raise FormatError(path, None, None, "expected an object keyed by map name")
    out: dict[str, dict[int, list[Description]]] = {}
    for mname, objs in data.items():
        if not isinstance(objs, dict):
            raise FormatError(path, mname, None, "expected an object keyed by object id")
        per_map: dict[int, list[Description]] = {}
        for key, entries in objs.items():
            if not isinstance(entries, list):
                raise FormatError(path, f"{mname}/{key}", None, "expected a list of descriptions")
            if not str(key).lstrip("-").isdigit():
                raise FormatError(path, f"{mname}/{key}", None, "object id keys must be integers")
            descs = []
            for j, e in enumerate(entries):
                c = _Checker(path, f"{mname}/{key}/{j}")
                if not isinstance(e, dict):
                    c.fail(None, "expected an object")
                target = c.get(e, "target")
                if not isinstance(target, str):
                    c.fail("target", "expected a string")
                descs.append(Description(target, c.str_list(c.get(e, "landmarks"), "landmarks"),
                                         c.str_list(e.get("surroundings", []), "surroundings")))
            per_map[int(key)] = descs
        out[mname] = per_map
    return out


def save_descriptions(path: str | Path, descs: dict[str, dict[int, list[Description]]]) -> None:
    write_json(path, {m: {str(i): [d.to_json() for d in ds] for i, ds in objs.items()} for m, objs in descs.items()})
