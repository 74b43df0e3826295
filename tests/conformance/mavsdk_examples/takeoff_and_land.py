"""MAVSDK example: connect, wait until the vehicle can fly, arm, take off, hover, land."""

import asyncio
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync


async def wait_until(what: str, check, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not await check():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not within {timeout_s:.0f} s")
        await asyncio.sleep(0.05)


async def run(url: str) -> None:
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(url)
        print(f"Waiting for a vehicle on {url} ...")
        system = await sdk.first_autopilot(timeout_s=30.0)
        if system is None:
            raise TimeoutError("no autopilot found")
        action, telemetry = ActionAsync(system), TelemetryAsync(system)
        print("-- Connected; waiting for a global position estimate and home")

        async def position_ok():
            h = await telemetry.health()
            return h.is_global_position_ok and h.is_home_position_ok
        await wait_until("global position and home", position_ok)
        alt_m = await action.get_takeoff_altitude()
        print("-- Arming")
        await action.arm()
        print(f"-- Taking off to {alt_m:.1f} m")
        await action.takeoff()

        async def at_altitude():
            return (await telemetry.position()).relative_altitude_m > alt_m - 0.4
        await wait_until("takeoff altitude", at_altitude)
        await asyncio.sleep(1.0)
        print("-- Landing")
        await action.land()

        async def landed():
            return not await telemetry.in_air() and not await telemetry.armed()
        await wait_until("landed and disarmed", landed)
        print("-- Landed and disarmed")


def main() -> int:
    url = sys.argv[1] if len(sys.argv) > 1 else "udpin://0.0.0.0:14540"
    try:
        asyncio.run(run(url))
    except Exception as e:  # an example reports any failure in one line
        print(f"takeoff_and_land failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
