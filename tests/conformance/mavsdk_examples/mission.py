"""MAVSDK example: upload a four-waypoint mission around home, return to launch after it, fly it.

Prints the mission progress, and ends when the vehicle has landed at its launch point after being in the air.
"""

import asyncio
import math
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

EARTH_RADIUS_M = 6371000.0
#: (north_m, east_m) of each waypoint from home, flown at 10 m above home
SQUARE_M = [(20.0, 0.0), (20.0, 20.0), (0.0, 20.0), (0.0, 5.0)]


def waypoint(lat_deg: float, lon_deg: float, north_m: float, east_m: float) -> MissionItem:
    lat = lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat_deg))))
    nan = float("nan")
    return MissionItem(lat, lon, 10.0, 5.0, True, nan, nan, MissionItem.CameraAction.NONE, nan, nan, 1.0, nan, nan,
                       MissionItem.VehicleAction.NONE)


async def run(url: str) -> None:
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(url)
        print(f"Waiting for a vehicle on {url} ...")
        system = await sdk.first_autopilot(timeout_s=30.0)
        if system is None:
            raise TimeoutError("no autopilot found")
        action, telemetry, mission = ActionAsync(system), TelemetryAsync(system), MissionAsync(system)
        deadline = time.monotonic() + 60.0
        while not (await telemetry.health()).is_home_position_ok:
            if time.monotonic() > deadline:
                raise TimeoutError("no home position")
            await asyncio.sleep(0.1)
        home = await telemetry.home()
        plan = MissionPlan([waypoint(home.latitude_deg, home.longitude_deg, n, e) for n, e in SQUARE_M])
        await mission.set_return_to_launch_after_mission(True)
        print(f"-- Uploading {len(SQUARE_M)} waypoints")
        await mission.upload_mission(plan)
        launch = await telemetry.position()  # RTL returns here: home is set again at arming
        print("-- Arming and starting the mission")
        await action.arm()
        await mission.start_mission()

        async def progress():
            async for p in mission.subscribe_mission_progress():
                print(f"Mission progress: {p.current}/{p.total}")

        printer = asyncio.ensure_future(progress())
        was_in_air = False
        deadline = time.monotonic() + 180.0
        try:
            async for in_air in telemetry.subscribe_in_air():
                was_in_air = was_in_air or in_air
                if was_in_air and not in_air:
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError("mission and return not finished within 180 s")
        finally:
            printer.cancel()
        if not await mission.is_mission_finished():
            raise RuntimeError("landed before the mission finished")
        p = await telemetry.position()
        dn = math.radians(p.latitude_deg - launch.latitude_deg) * EARTH_RADIUS_M
        de = math.radians(p.longitude_deg - launch.longitude_deg) * EARTH_RADIUS_M * math.cos(math.radians(p.latitude_deg))
        print(f"-- Mission finished; landed {math.hypot(dn, de):.1f} m from the launch point")
        if math.hypot(dn, de) > 5.0:
            raise RuntimeError("did not return to the launch point")


def main() -> int:
    url = sys.argv[1] if len(sys.argv) > 1 else "udpin://0.0.0.0:14540"
    try:
        asyncio.run(run(url))
    except Exception as e:  # an example reports any failure in one line
        print(f"mission failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
