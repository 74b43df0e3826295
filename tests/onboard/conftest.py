"""Fixtures for the onboard agent's unit tests: a small map, its geo frame, a fake camera, the tiny city."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from fakemap import GROUND_M
from tinycity import make_tiny_city

from hett_uav.citynav.geo import GeoAnchor, MapGeo
from hett_uav.citynav.mapinfo import MapBounds
from hett_uav.onboard.link import FakeVehicle
from hett_uav.onboard.safety import SafetyLimits


@dataclass
class FakeFrame:
    rgb: np.ndarray
    depth_m: np.ndarray
    capture_time_s: float


class FakeCamera:
    """Blank frames stamped with the fake vehicle's clock; `stale_for` frames come back 5 s old."""

    def __init__(self, vehicle: FakeVehicle):
        self.vehicle = vehicle
        self.stale_for = 0
        self.captures = 0

    def capture(self, timeout_s: float = 5.0) -> FakeFrame:
        self.captures += 1
        t = self.vehicle.telemetry().vehicle_time_s
        if self.stale_for > 0:
            self.stale_for -= 1
            t -= 5.0
        return FakeFrame(np.zeros((224, 224, 3), np.uint8), np.full((256, 256), 50.0, np.float32), t)


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    """The tiny city data root (tinycity.py), made once per test module."""
    return make_tiny_city(tmp_path_factory.mktemp("tinycity"))


@pytest.fixture
def bounds():
    return MapBounds("testmap_block_1", 0.0, 0.0, 400.0, 400.0, 4000, 4000, GROUND_M)


@pytest.fixture
def geo():
    return MapGeo(GeoAnchor(52.4775, -1.9020, 0.0))


@pytest.fixture
def limits(bounds):
    return SafetyLimits.for_map(bounds, GROUND_M)


@pytest.fixture
def vehicle(geo):
    lat, lon, alt = geo.xy_to_wgs84(100.0, 100.0, GROUND_M)
    return FakeVehicle(home_lat_deg=lat, home_lon_deg=lon, home_alt_amsl_m=alt, speed_m_s=10.0, climb_m_s=10.0,
                       speedup=20.0, offboard_loss_s=3.0)


@pytest.fixture
def camera(vehicle):
    return FakeCamera(vehicle)
