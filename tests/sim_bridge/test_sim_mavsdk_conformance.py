"""MAVSDK-Python 4.x flies the vehicle end to end, in accelerated sim time."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from sim_helpers import free_port

from sim_bridge.vehicle import SimVehicle, VehicleConfig

mavsdk = pytest.importorskip("mavsdk.asyncio")
pytestmark = [pytest.mark.mavlink, pytest.mark.slow]

SPEEDUP = 4.0  # MAVSDK streams offboard setpoints at 20 Hz wall: 5 Hz in sim time, above PX4's 2 Hz rule


async def _until(fn, what: str, timeout_wall_s: float = 30.0, every_s: float = 0.05):
    deadline = time.monotonic() + timeout_wall_s
    while time.monotonic() < deadline:
        value = await fn()
        if value:
            return value
        await asyncio.sleep(every_s)
    raise AssertionError(f"MAVSDK: {what} not seen within {timeout_wall_s} s")


async def _flow(port: int, v: SimVehicle) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK found no autopilot"
        action, tel = ActionAsync(system), TelemetryAsync(system)
        offboard, mission = OffboardAsync(system), MissionAsync(system)

        await _until(tel.health_all_ok, "health_all_ok")
        await action.set_takeoff_altitude(6.0)
        assert abs(await action.get_takeoff_altitude() - 6.0) < 1e-3
        assert v.params["MIS_TAKEOFF_ALT"] == pytest.approx(6.0)

        await action.arm()
        await action.takeoff()

        async def up():
            return (await tel.position()).relative_altitude_m > 5.6
        await _until(up, "takeoff to 6 m")
        assert await tel.in_air()

        # goto 20 m north at the same altitude
        pos = await tel.position()
        geo, (cx, cy) = v.config.world.geo, v.config.world.centre_xy
        lat, lon, _ = geo.xy_to_wgs84(cx, cy + 20, 0)
        await action.goto_location(lat, lon, pos.absolute_altitude_m, 0.0)

        async def there():
            p = await tel.position()
            return abs(p.latitude_deg - lat) < 2e-6 and abs(p.longitude_deg - lon) < 3e-6
        await _until(there, "goto location")

        # offboard: hold here, then move 8 m east, then stop
        pv = (await tel.position_velocity_ned()).position
        await offboard.set_position_ned(PositionNedYaw(pv.north_m, pv.east_m, pv.down_m, 0.0))
        await asyncio.sleep(1.2 / SPEEDUP + 0.3)  # PX4 wants about 1 s of stream before Offboard
        await offboard.start()
        assert await offboard.is_active()
        await offboard.set_position_ned(PositionNedYaw(pv.north_m, pv.east_m + 8.0, pv.down_m, 90.0))

        async def moved():
            q = (await tel.position_velocity_ned()).position
            return abs(q.east_m - pv.east_m - 8.0) < 0.4 and abs(q.north_m - pv.north_m) < 0.4
        await _until(moved, "offboard move")
        await offboard.stop()
        assert not await offboard.is_active()

        # mission: upload, download, fly with progress
        def item(dx, dy, alt):
            la, lo, _ = geo.xy_to_wgs84(cx + dx, cy + dy, 0)
            return MissionItem(la, lo, alt, 5.0, True, float("nan"), float("nan"), MissionItem.CameraAction.NONE,
                               float("nan"), float("nan"), 1.0, float("nan"), float("nan"),
                               MissionItem.VehicleAction.NONE)
        items = [item(10, 10, 8.0), item(-10, 10, 8.0), item(-10, -5, 6.0)]
        await mission.upload_mission(MissionPlan(items))
        back = await mission.download_mission()
        assert len(back.mission_items) == len(items)
        for a, b in zip(back.mission_items, items, strict=True):
            assert abs(a.latitude_deg - b.latitude_deg) < 1e-6
            assert abs(a.relative_altitude_m - b.relative_altitude_m) < 1e-3
        await mission.start_mission()
        seen = set()

        async def finished():
            pr = await mission.mission_progress()
            seen.add((pr.current, pr.total))
            return await mission.is_mission_finished()
        await _until(finished, "mission finished", 60.0)
        assert any(total == len(items) and 0 < cur for cur, total in seen), seen
        s = v.commander.state
        assert math.hypot(s.x_m - cx + 10, s.y_m - cy + 5) < 2.0

        await action.land()

        async def on_ground():
            return not await tel.in_air()
        await _until(on_ground, "landing", 60.0)

        async def disarmed():
            return not await tel.armed()
        await _until(disarmed, "auto disarm", 30.0)


def test_mavsdk_connect_arm_takeoff_goto_offboard_mission_land(world):
    port = free_port()
    v = SimVehicle(VehicleConfig(world=world, speedup=SPEEDUP, api_port=port, gcs_port=None))
    v.start()
    try:
        asyncio.run(asyncio.wait_for(_flow(port, v), timeout=150))
    finally:
        v.stop()
    assert not v.commander.armed
