"""Several flights in one vehicle session: LOCAL_NED setpoints stay relative to the estimator's origin
while home moves to each new take-off point (as PX4 does), so every flight reaches its steps."""

from __future__ import annotations

import math
import time

import pytest
from fakemap import GROUND_M
from flightcheck import fly_cli, read_flight, step_errors_m
from tinycity import MAP, START

from hett_uav.onboard.agent import Agent, AgentConfig
from hett_uav.onboard.scripted import ScriptedPolicy
from hett_uav.onboard.simproc import SimLaunch, SimProcess, free_udp_port

MAX_STEP_ERROR_M = 2.0


def test_two_flights_on_one_fake_vehicle(vehicle, camera, geo, limits):
    """The second flight takes off 140 m from the first home: its setpoints must not be offset by that."""
    finals, lines = [], []
    for goal in ((200.0, 180.0), (120.0, 280.0)):
        agent = Agent(vehicle, camera, ScriptedPolicy(goal_xy_map=goal), geo, limits, GROUND_M,
                      config=AgentConfig(on_arrival="land"), print_fn=lines.append)
        r = agent.fly("go", [], None)
        assert r.outcome == "arrived", r.detail
        errors = step_errors_m(r.decisions)
        assert errors and max(errors) <= MAX_STEP_ERROR_M, errors
        finals.append(r.final_xy_map)
        assert math.hypot(r.final_xy_map[0] - goal[0], r.final_xy_map[1] - goal[1]) < 6.0
        t0_s = vehicle.telemetry().vehicle_time_s  # 6 s of sim between the flights: the first's stream is stale
        while vehicle.telemetry().vehicle_time_s < t0_s + 6.0:
            time.sleep(0.01)
    t = vehicle.telemetry()
    assert math.hypot(t.home_north_m, t.home_east_m) > 50.0  # home moved at the second arm; the origin did not
    # landed, the vehicle was back in Offboard (as PX4), where it cannot arm: the agent chose Hold first
    assert sum("fails its pre-arm checks in OFFBOARD: switching to HOLD" in ln for ln in lines) == 1


@pytest.mark.mavlink
@pytest.mark.slow
def test_three_flights_in_one_sim_bridge_session(tiny_root, tmp_path):
    """`hett-uav fly --connect` three times to one `hett-uav sim`: each flight lands where the next starts."""
    port = free_udp_port()
    launch = SimLaunch(data_root=tiny_root, map_name=MAP, start=START, speedup=10.0, api_port=port)
    with SimProcess(launch, log_path=tmp_path / "sim.log") as sim:
        origins = []
        for i, name in enumerate(("Merton Hall", "Royal Oak Tavern", "Saint Aldate Church")):
            logs = tmp_path / f"flight{i}"
            done = fly_cli(["--data", str(tiny_root), "--map", MAP, "--instruction", f"fly to the {name}",
                            "--policy", "scripted", "--connect", f"udpin:127.0.0.1:{port}",
                            "--camera", f"tcp://{sim.camera[0]}:{sim.camera[1]}", "--on-arrival", "land",
                            "--log-dir", str(logs), "--no-png"])
            assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
            decisions, origin = read_flight(logs)
            errors = step_errors_m(decisions)
            assert errors and max(errors) <= MAX_STEP_ERROR_M, (name, errors)
            origins.append(origin)
    first = origins[0]["origin_wgs84"]
    for o in origins[1:]:
        assert o["origin_wgs84"] == pytest.approx(first, abs=1e-7)
        assert o["source"] == "GPS_GLOBAL_ORIGIN"
        assert math.hypot(*o["home_ned"][:2]) > 30.0  # each later flight armed away from the origin
