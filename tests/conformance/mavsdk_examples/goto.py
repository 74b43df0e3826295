"""MAVSDK example: take off, fly to a global position 10 m above home (goto_location), land there."""

import asyncio
import math
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

NORTH_M, EAST_M, ABOVE_HOME_M = 30.0, 20.0, 10.0
EARTH_RADIUS_M = 6371000.0


async def wait_until(what: str, check, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not await check():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not within {timeout_s:.0f} s")
        await asyncio.sleep(0.05)


def offset_deg(lat_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """(dlat, dlon) of a small north/east offset at a latitude (spherical Earth)."""
    dlat = math.degrees(north_m / EARTH_RADIUS_M)
    return dlat, math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat_deg))))


def distance_m(lat1, lon1, lat2, lon2) -> float:
    dn = math.radians(lat2 - lat1) * EARTH_RADIUS_M
    de = math.radians(lon2 - lon1) * EARTH_RADIUS_M * math.cos(math.radians(lat1))
    return math.hypot(dn, de)


async def run(url: str) -> None:
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(url)
        print(f"Waiting for a vehicle on {url} ...")
        system = await sdk.first_autopilot(timeout_s=30.0)
        if system is None:
            raise TimeoutError("no autopilot found")
        action, telemetry = ActionAsync(system), TelemetryAsync(system)

        async def position_ok():
            h = await telemetry.health()
            return h.is_global_position_ok and h.is_home_position_ok
        await wait_until("global position and home", position_ok)
        home = await telemetry.home()
        flying_alt_m = home.absolute_altitude_m + ABOVE_HOME_M
        print(f"-- Home at {home.latitude_deg:.7f}, {home.longitude_deg:.7f}, {home.absolute_altitude_m:.1f} m AMSL")
        print("-- Arming and taking off")
        await action.arm()
        await action.takeoff()

        async def in_air():
            return (await telemetry.position()).relative_altitude_m > 1.5
        await wait_until("airborne", in_air)
        here = await telemetry.position()
        dlat, dlon = offset_deg(here.latitude_deg, NORTH_M, EAST_M)
        lat, lon = here.latitude_deg + dlat, here.longitude_deg + dlon
        print(f"-- Going to {lat:.7f}, {lon:.7f} at {flying_alt_m:.1f} m AMSL")
        await action.goto_location(lat, lon, flying_alt_m, 0.0)

        async def arrived():
            p = await telemetry.position()
            return distance_m(p.latitude_deg, p.longitude_deg, lat, lon) < 2.0 and \
                abs(p.absolute_altitude_m - flying_alt_m) < 1.0
        await wait_until("goto target", arrived)
        print("-- Arrived; landing")
        await action.land()

        async def landed():
            return not await telemetry.in_air() and not await telemetry.armed()
        await wait_until("landed and disarmed", landed)
        p = await telemetry.position()
        print(f"-- Landed {distance_m(p.latitude_deg, p.longitude_deg, lat, lon):.1f} m from the target")


def main() -> int:
    url = sys.argv[1] if len(sys.argv) > 1 else "udpin://0.0.0.0:14540"
    try:
        asyncio.run(run(url))
    except Exception as e:  # an example reports any failure in one line
        print(f"goto failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
