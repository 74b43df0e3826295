"""The 40 real CityNav maps: bounds, raster size and ground level (from the released data)."""

from __future__ import annotations

import csv
import functools
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from hett_uav.errors import FormatError

RES_M = 0.1
VAL_UNSEEN_MAPS = ("birmingham_block_5", "cambridge_block_2", "cambridge_block_3", "cambridge_block_10")
_NAME_RE = re.compile(r"^(?P<area>[a-z]+)_block_(?P<block>\d+)$")


@dataclass(frozen=True)
class MapBounds:
    """A map's extent in xy_map (metres; x_min / y_max are raster pixel edges) and its ground level."""

    name: str
    x_min: float
    y_min: float
    x_max: float
    y_max: float
    width_px: int
    height_px: int
    ground_level_m: float

    @property
    def centre_xy(self) -> tuple[float, float]:
        return (0.5 * (self.x_min + self.x_max), 0.5 * (self.y_min + self.y_max))


def split_map_name(name: str) -> tuple[str, str]:
    """`birmingham_block_3` -> ('birmingham', '3')."""
    m = _NAME_RE.match(name)
    if not m:
        raise ValueError(f"map name {name!r} is not of the form '<area>_block_<n>'")
    return m["area"], m["block"]


def map_name(area: str, block: object) -> str:
    return f"{area}_block_{block}"


def read_bounds_csv(path: str | Path) -> dict[str, MapBounds]:
    """Read a bounds table (`map_name,x_min,y_min,x_max,y_max,width_px,height_px,ground_level_m`)."""
    with open(path, newline="", encoding="utf-8") as f:
        return _parse_bounds(csv.DictReader(f), path)


def _parse_bounds(rows, path) -> dict[str, MapBounds]:
    out: dict[str, MapBounds] = {}
    for i, row in enumerate(rows):
        try:
            b = MapBounds(
                name=row["map_name"],
                x_min=float(row["x_min"]),
                y_min=float(row["y_min"]),
                x_max=float(row["x_max"]),
                y_max=float(row["y_max"]),
                width_px=int(row["width_px"]),
                height_px=int(row["height_px"]),
                ground_level_m=float(row["ground_level_m"]),
            )
        except KeyError as exc:
            raise FormatError(path, i, exc.args[0], "missing column") from None
        except (TypeError, ValueError) as exc:
            raise FormatError(path, i, None, f"bad value: {exc}") from None
        out[b.name] = b
    return out


def write_bounds_csv(path: str | Path, table: dict[str, MapBounds]) -> None:
    from hett_uav.io import atomic_write

    with atomic_write(path) as f:
        f.write("map_name,x_min,y_min,x_max,y_max,width_px,height_px,ground_level_m\n")
        for b in table.values():
            f.write(
                f"{b.name},{b.x_min:.3f},{b.y_min:.3f},{b.x_max:.3f},{b.y_max:.3f},"
                f"{b.width_px},{b.height_px},{b.ground_level_m:.2f}\n"
            )


@functools.lru_cache(maxsize=1)
def real_map_table() -> dict[str, MapBounds]:
    """The 40 real maps, as published with CityNav."""
    text = resources.files("hett_uav.citynav").joinpath("citynav_maps.csv").read_text(encoding="utf-8")
    return _parse_bounds(csv.DictReader(text.splitlines()), "citynav_maps.csv")
