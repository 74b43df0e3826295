"""MAVSDK example: subscribe to position, battery, GPS info, in-air state and flight mode; print them.

Ends after three updates of each (exit 1 if any stream stays silent for 30 s).
"""

import asyncio
import sys

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

UPDATES = 3


async def take(name: str, stream, fmt) -> None:
    n = 0
    async for value in stream:
        print(f"{name}: {fmt(value)}")
        n += 1
        if n >= UPDATES:
            return


async def run(url: str) -> None:
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(url)
        print(f"Waiting for a vehicle on {url} ...")
        system = await sdk.first_autopilot(timeout_s=30.0)
        if system is None:
            raise TimeoutError("no autopilot found")
        tel = TelemetryAsync(system)
        streams = [
            take("position", tel.subscribe_position(),
                 lambda p: f"{p.latitude_deg:.7f} {p.longitude_deg:.7f} {p.relative_altitude_m:.1f} m"),
            take("battery", tel.subscribe_battery(), lambda b: f"{b.remaining_percent:.0f} %"),
            take("gps_info", tel.subscribe_gps_info(), lambda g: f"{g.num_satellites} satellites, {g.fix_type}"),
            take("in_air", tel.subscribe_in_air(), str),
            take("flight_mode", tel.subscribe_flight_mode(), str),
        ]
        await asyncio.wait_for(asyncio.gather(*streams), 30.0)


def main() -> int:
    url = sys.argv[1] if len(sys.argv) > 1 else "udpin://0.0.0.0:14540"
    try:
        asyncio.run(run(url))
    except Exception as e:  # an example reports any failure in one line
        print(f"telemetry failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
