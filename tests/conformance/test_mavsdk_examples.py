"""MAVSDK-Python's example programs (tests/conformance/mavsdk_examples), unchanged, on both vehicles."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mavsdk.asyncio")
pytestmark = [pytest.mark.slow, pytest.mark.mavlink]

EXAMPLES = Path(__file__).resolve().parent / "mavsdk_examples"
#: program -> lines its output must contain (in order, except for ANY_ORDER programs)
EXPECT = {
    "telemetry.py": ["position: ", "battery: ", "gps_info: ", "in_air: False", "flight_mode: "],
    "takeoff_and_land.py": ["-- Arming", "-- Taking off", "-- Landing", "-- Landed and disarmed"],
    "goto.py": ["-- Going to", "-- Arrived; landing", "-- Landed"],
    "offboard_position_ned.py": ["-- Starting offboard", "-- Go to 0 m north, 10 m east", "-- Stopping offboard",
                                 "-- Landed and disarmed"],
    "mission.py": ["-- Uploading 4 waypoints", "Mission progress: 4/", "-- Mission finished; landed"],
}
#: programs whose streams print concurrently, so their lines interleave in any order
ANY_ORDER = {"telemetry.py"}


@pytest.mark.parametrize("program", list(EXPECT))
def test_example_program(vehicle, program):
    r = subprocess.run([sys.executable, str(EXAMPLES / program), vehicle.url("api", "mavsdk")],
                       capture_output=True, text=True, timeout=240)
    out = r.stdout
    assert r.returncode == 0, f"{program} on {vehicle.name}: rc {r.returncode}\n{out[-1500:]}\n{r.stderr[-1500:]}"
    pos = 0
    for line in EXPECT[program]:
        i = out.find(line, pos)
        assert i >= 0, f"{program} on {vehicle.name}: {line!r} missing after offset {pos}:\n{out}"
        if program not in ANY_ORDER:
            pos = i + len(line)
    if vehicle.name == "sim_bridge":  # our vehicle takes the stock flow at once; only PX4's race may need the retry
        assert "-- Offboard denied" not in out, f"{program} on sim_bridge needed a retry:\n{out}"
