"""MAVSDK example: arm, send one setpoint, start Offboard, fly a square of NED positions, stop, land.

As MAVSDK's example, one initial setpoint is sent before offboard.start() (PX4 needs a setpoint
fresher than COM_OF_LOSS_T, not a long stream). PX4's commander judges that freshness in its own loop, so a
start sent the instant after the first setpoint is now and then denied (seen on PX4 SIH in CI); the program
then tries once more 0.5 s later, with MAVSDK still resending the setpoint. If the vehicle refuses Offboard
again, it disarms and exits.
The square is flown relative to where the vehicle stands, at 5 m, turning to face each leg. MAVSDK's
telemetry holds NaN until the first LOCAL_POSITION_NED arrives, and the health flag can come first: a start
point read then is NaN, every setpoint made from it PX4 drops as "SET_POSITION_TARGET_LOCAL_NED invalid" and
Offboard is denied (seen in CI), so the program waits for a finite position too.
"""

import asyncio
import math
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, PositionNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

#: (north, east, down, yaw_deg) relative to the start point
SQUARE = [(0.0, 0.0, -5.0, 0.0), (5.0, 0.0, -5.0, 90.0), (5.0, 10.0, -5.0, 180.0), (0.0, 10.0, -5.0, 270.0)]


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
        action, telemetry, offboard = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)

        async def local_ok():
            if not (await telemetry.health()).is_local_position_ok:
                return False
            p = (await telemetry.position_velocity_ned()).position
            return all(math.isfinite(v) for v in (p.north_m, p.east_m, p.down_m))
        await wait_until("local position", local_ok)
        start = (await telemetry.position_velocity_ned()).position
        n0, e0, d0 = start.north_m, start.east_m, start.down_m
        print("-- Arming")
        await action.arm()
        print("-- Setting the initial setpoint")
        await offboard.set_position_ned(PositionNedYaw(n0, e0, d0, 0.0))
        print("-- Starting offboard")
        try:
            try:
                await offboard.start()
            except OffboardError as error:
                print(f"-- Offboard denied ({error}); retrying once in 0.5 s")
                await asyncio.sleep(0.5)
                await offboard.start()
        except OffboardError as error:
            print(f"Starting offboard failed: {error}; disarming", file=sys.stderr)
            await action.disarm()
            raise
        for north, east, down, yaw in SQUARE:
            target = (n0 + north, e0 + east, d0 + down)
            print(f"-- Go to {north:.0f} m north, {east:.0f} m east, {-down:.0f} m up, facing {yaw:.0f} deg")
            await offboard.set_position_ned(PositionNedYaw(*target, yaw))

            async def reached(t=target):
                p = (await telemetry.position_velocity_ned()).position
                return abs(p.north_m - t[0]) < 0.5 and abs(p.east_m - t[1]) < 0.5 and abs(p.down_m - t[2]) < 0.5
            await wait_until(f"setpoint {target}", reached)
        print("-- Stopping offboard")
        await offboard.stop()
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
        print(f"offboard_position_ned failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
