"""sim_bridge: a software PX4-flavoured quadrotor over MAVLink, with a CityNav camera.

    from sim_bridge.vehicle import SimVehicle, VehicleConfig
    from sim_bridge.world import World
    with SimVehicle(VehicleConfig(world=World.load(None, None), api_port=14540)) as v:
        ...

`hett-uav sim` runs the same vehicle as its own process. See docs/sim_bridge.md.
"""

from sim_bridge.clock import SimClock
from sim_bridge.vehicle import SimVehicle, VehicleConfig, VehicleError
from sim_bridge.world import World

__all__ = ["SimClock", "SimVehicle", "VehicleConfig", "VehicleError", "World"]
