"""Geodetic frames for maps that have none: xy_map <-> wgs84 <-> ned (from a home point), via pyproj.

CityNav's maps are in a local metric frame without a georeference. Each city gets a geodetic anchor:
the WGS84 point of its (x=0, y=0) and the altitude of z=0. The map frame is an azimuthal equidistant
projection about that anchor (x east, y north); NED about a home point uses the same projection centred on
home, as PX4's local frame does. Altitudes are treated as AMSL (geoid separation is not modelled).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

from pyproj import Transformer

from hett_uav.errors import FormatError

#: An agent's pose: (x, y, z, yaw_rad) in xy_map, z absolute, yaw CCW from east wrapped to (-pi, pi].
Pose = tuple[float, float, float, float]

#: Default anchors near the two surveyed cities (SensatUrban: Birmingham and Cambridge, UK).
DEFAULT_ANCHORS = {
    "birmingham": (52.4775, -1.9020, 0.0),
    "cambridge": (52.2015, 0.1165, 0.0),
}


@dataclass(frozen=True)
class GeoAnchor:
    """WGS84 position of a map frame's origin (x=0, y=0) and the AMSL altitude of z=0."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float = 0.0


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def yaw_to_heading(yaw_rad: float) -> float:
    """Map yaw (CCW from east) to compass heading / NED yaw (CW from north), in (-pi, pi]."""
    return wrap_pi(math.pi / 2.0 - yaw_rad)


def heading_to_yaw(heading_rad: float) -> float:
    """Compass heading / NED yaw (CW from north) to map yaw (CCW from east), in (-pi, pi]."""
    return wrap_pi(math.pi / 2.0 - heading_rad)


def default_anchor(map_name: str, anchors: dict[str, GeoAnchor] | None = None) -> GeoAnchor:
    """The anchor for a map: an explicit per-map or per-area entry first, then the city default."""
    area = map_name.split("_block_")[0]
    if anchors:
        for key in (map_name, area):
            if key in anchors:
                return anchors[key]
    lat, lon, alt = DEFAULT_ANCHORS.get(area, DEFAULT_ANCHORS["birmingham"])
    return GeoAnchor(lat, lon, alt)


def load_anchors(path: str | Path) -> dict[str, GeoAnchor]:
    """Read `{map_or_area: {"lat_deg": .., "lon_deg": .., "alt_amsl_m": ..}}`."""
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(path, None, None, f"not valid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise FormatError(path, None, None, "expected an object keyed by map or area name")
    out = {}
    for key, rec in raw.items():
        try:
            lat, lon = float(rec["lat_deg"]), float(rec["lon_deg"])
            alt = float(rec.get("alt_amsl_m", 0.0))
        except KeyError as exc:
            raise FormatError(path, key, exc.args[0], "missing") from None
        except (TypeError, ValueError, AttributeError):
            raise FormatError(path, key, None, "lat_deg/lon_deg/alt_amsl_m must be numbers") from None
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise FormatError(path, key, "lat_deg", f"out of range: {lat}, {lon}")
        out[key] = GeoAnchor(lat, lon, alt)
    return out


@functools.lru_cache(maxsize=64)
def _aeqd(lat_deg: float, lon_deg: float) -> tuple[Transformer, Transformer]:
    proj = f"+proj=aeqd +lat_0={lat_deg!r} +lon_0={lon_deg!r} +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    fwd = Transformer.from_crs("EPSG:4326", proj, always_xy=True)
    inv = Transformer.from_crs(proj, "EPSG:4326", always_xy=True)
    return fwd, inv


class MapGeo:
    """Converts between a map's xy_map (+z elevation) and wgs84 (lat, lon, AMSL)."""

    def __init__(self, anchor: GeoAnchor):
        self.anchor = anchor
        self._fwd, self._inv = _aeqd(anchor.lat_deg, anchor.lon_deg)

    def xy_to_wgs84(self, x_m: float, y_m: float, z_m: float = 0.0) -> tuple[float, float, float]:
        lon, lat = self._inv.transform(x_m, y_m)
        return float(lat), float(lon), float(z_m + self.anchor.alt_amsl_m)

    def wgs84_to_xy(self, lat_deg: float, lon_deg: float, alt_amsl_m: float = 0.0) -> tuple[float, float, float]:
        x, y = self._fwd.transform(lon_deg, lat_deg)
        return float(x), float(y), float(alt_amsl_m - self.anchor.alt_amsl_m)


class NedFrame:
    """North-east-down metres about a home point (azimuthal equidistant, as PX4's local frame)."""

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_amsl_m: float):
        self.lat0_deg, self.lon0_deg, self.alt0_amsl_m = lat0_deg, lon0_deg, alt0_amsl_m
        self._fwd, self._inv = _aeqd(lat0_deg, lon0_deg)

    def wgs84_to_ned(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> tuple[float, float, float]:
        east, north = self._fwd.transform(lon_deg, lat_deg)
        return float(north), float(east), float(self.alt0_amsl_m - alt_amsl_m)

    def ned_to_wgs84(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        lon, lat = self._inv.transform(east_m, north_m)
        return float(lat), float(lon), float(self.alt0_amsl_m - down_m)


class MapNed:
    """xy_map <-> ned about a home given in xy_map: the composition the agent and the vehicle both use."""

    def __init__(self, geo: MapGeo, home_x_m: float, home_y_m: float, home_z_m: float):
        self.geo = geo
        self.home_xyz = (home_x_m, home_y_m, home_z_m)
        self.ned = NedFrame(*geo.xy_to_wgs84(home_x_m, home_y_m, home_z_m))

    def xy_to_ned(self, x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
        return self.ned.wgs84_to_ned(*self.geo.xy_to_wgs84(x_m, y_m, z_m))

    def ned_to_xy(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        return self.geo.wgs84_to_xy(*self.ned.ned_to_wgs84(north_m, east_m, down_m))
