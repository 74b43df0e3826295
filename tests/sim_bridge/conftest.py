"""Fixtures for the vehicle tests: a small synthetic map and started vehicles with a pymavlink GCS."""

from __future__ import annotations

import socket

import pytest
from sim_helpers import Gcs, free_port, make_raster

from hett_uav.citynav.raster import MapRaster
from sim_bridge.vehicle import SimVehicle, VehicleConfig
from sim_bridge.world import World


@pytest.fixture(scope="session")
def raster() -> MapRaster:
    return make_raster()


@pytest.fixture(scope="session")
def world(raster) -> World:
    return World.from_raster(raster)


@pytest.fixture
def make_vehicle(world):
    """Factory: a started vehicle whose API link sends to a fresh pymavlink Gcs; all stopped at teardown."""
    made = []

    def _make(speedup: float | None = 10.0, params=None, camera: bool = False, tcp: bool = False, gcs: bool = True,
              **kw):
        port = free_port()
        g = Gcs(port) if gcs else None
        cfg = VehicleConfig(world=world, speedup=speedup, api_port=port, gcs_port=None,
                            camera_port=0 if camera else None, tcp_port=free_port(socket.SOCK_STREAM) if tcp else None,
                            params=params or {}, **kw)
        v = SimVehicle(cfg)
        made.append((v, g))
        v.start()
        if g is not None:
            g.wait_heartbeat()
        return v, g

    yield _make
    for v, g in made:
        v.stop()
        if g is not None:
            g.close()
