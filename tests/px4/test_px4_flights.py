"""The agent flies real PX4 SITL (SIH), unchanged: `hett-uav fly --connect` to PX4's onboard link, frames
from `hett-uav camera --follow` on PX4's camera link, an operator on its ground-station link."""

from __future__ import annotations

import math
import time

import pytest
from flightcheck import fly_cli, read_flight, step_errors_m
from px4sih import SPEED, FlyProcess, Rig, needs_px4, print_home
from tinycity import MAP, START, make_tiny_city

from hett_uav.errors import EXIT_OK, EXIT_OPERATOR

pytestmark = [needs_px4, pytest.mark.mavlink, pytest.mark.slow]

OFFBOARD = 6 << 16
MAX_STEP_ERROR_M = 2.0


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return make_tiny_city(tmp_path_factory.mktemp("tinycity"))


@pytest.fixture
def tiny_rig(tiny_root, tmp_path):
    home = print_home("--data", str(tiny_root), "--map", MAP, "--start", f"{START[0]},{START[1]}")
    with Rig(tmp_path / "px4", tiny_root, MAP, home, SPEED) as rig:
        yield rig


def _scripted(rig, root, landmark: str, log_dir, *extra: str) -> list[str]:
    return [*rig.fly_args(root, MAP), "--instruction", f"fly to the {landmark}", "--policy", "scripted",
            "--log-dir", str(log_dir), "--no-png", *extra]


def test_three_flights_in_one_px4_session(tiny_rig, tiny_root, tmp_path):
    """PX4 moves home to each take-off point and keeps its LOCAL_NED origin: every step is reached."""
    origins = []
    for i, name in enumerate(("Merton Hall", "Royal Oak Tavern", "Saint Aldate Church")):
        done = fly_cli(_scripted(tiny_rig, tiny_root, name, tmp_path / f"flight{i}", "--on-arrival", "land"))
        assert done.returncode == EXIT_OK, done.stdout[-3000:] + done.stderr[-2000:]
        decisions, origin = read_flight(tmp_path / f"flight{i}")
        errors = step_errors_m(decisions)
        assert errors and max(errors) <= MAX_STEP_ERROR_M, (name, errors)
        origins.append(origin)
    assert all(o["source"] == "GPS_GLOBAL_ORIGIN" for o in origins)
    for o in origins[1:]:
        assert o["origin_wgs84"] == pytest.approx(origins[0]["origin_wgs84"], abs=1e-7)
        assert math.hypot(*o["home_ned"][:2]) > 30.0  # PX4 set home where it armed, far from the origin


def test_operator_takeover_from_the_ground_station_link(tiny_rig, tiny_root, tmp_path):
    """An operator switches PX4 to Hold from its GCS link mid-flight: the agent stops commanding."""
    fly = FlyProcess(_scripted(tiny_rig, tiny_root, "Saint Aldate Church", tmp_path / "logs"))
    try:
        assert fly.wait_line("step  1", 120.0), fly.output[-3000:]
        gcs = tiny_rig.gcs
        assert gcs.command(176, 1, 4, 3) == 0  # DO_SET_MODE Auto/Loiter (Hold), as QGroundControl sends it
        assert fly.wait(60.0) == EXIT_OPERATOR, fly.output[-3000:]
        assert "operator took control" in fly.output
        gcs.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == (4 << 16 | 3 << 24)
                 and m.base_mode & 128, 5.0)  # still holding, armed, in the air
    finally:
        fly.close()


def test_agent_killed_mid_flight_px4_fails_safe(tiny_rig, tiny_root, tmp_path):
    """kill -9 of the agent in Offboard: PX4's offboard-loss failsafe takes the vehicle out of Offboard."""
    fly = FlyProcess(_scripted(tiny_rig, tiny_root, "Saint Aldate Church", tmp_path / "logs"))
    gcs = tiny_rig.gcs
    try:
        assert fly.wait_line("step  1", 120.0), fly.output[-3000:]
        gcs.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == OFFBOARD, 5.0)
        fly.kill()
        hb = gcs.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode != OFFBOARD,
                      (5.0 + 2.0) / SPEED + 3.0)  # COM_OF_LOSS_T 5 s of PX4 time (RIG_PARAMS)
        assert hb.base_mode & 128  # armed: it failed safe in the air, not by cutting motors
        time.sleep(1.0)
        assert any("failsafe" in t.lower() or "offboard" in t.lower() for t in gcs.texts), gcs.texts
    finally:
        fly.close()
