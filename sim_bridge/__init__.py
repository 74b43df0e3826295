"""sim_bridge: a software PX4-flavoured quadrotor over MAVLink, with a CityNav camera.

    from sim_bridge.vehicle import SimVehicle, VehicleConfig
    from sim_bridge.world import World
    with SimVehicle(VehicleConfig(world=World.load(None, None), api_port=14540)) as v:
        ...

`hett-uav sim` runs the same vehicle as its own process. See docs/sim_bridge.md.
"""

import importlib

__all__ = ["SimClock", "SimVehicle", "VehicleConfig", "VehicleError", "World"]
_WHERE = {"SimClock": "clock", "SimVehicle": "vehicle", "VehicleConfig": "vehicle", "VehicleError": "vehicle",
          "World": "world"}


def __getattr__(name: str):
    """The package's names are imported when first used, so `hett-uav sim --help` stays fast."""
    if name in _WHERE:
        return getattr(importlib.import_module(f"sim_bridge.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'sim_bridge' has no attribute {name!r}")
