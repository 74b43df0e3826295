"""MAVProxy, as a subprocess, connects, fetches parameters, changes mode, arms, takes off and lands."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from sim_helpers import MAVPROXY, Mavproxy, free_port, wait_for

from sim_bridge.commander import Mode
from sim_bridge.vehicle import SimVehicle, VehicleConfig

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]


def _wait(pred, what: str, timeout_s: float):
    if not wait_for(pred, timeout_s):
        raise AssertionError(f"MAVProxy flow: {what} not reached within {timeout_s} s")


@pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy (mavproxy.py) not installed")
def test_mavproxy_params_mode_arm_takeoff_land(world, tmp_path):
    port = free_port()
    v = SimVehicle(VehicleConfig(world=world, speedup=2.0, api_port=None, gcs_port=port))
    v.start()
    mp = Mavproxy(port, tmp_path)
    send, said = mp.send, mp.said
    try:
        _wait(lambda: said(r"Received \d+ parameters"), "parameter download", 30)
        n = int(next(re.search(r"Received (\d+) parameters", ln).group(1) for ln in mp.lines if "Received" in ln))
        assert n == len(v.params)
        send("param set MIS_TAKEOFF_ALT 4")
        _wait(lambda: v.params["MIS_TAKEOFF_ALT"] == 4.0, "param set", 10)
        send("param set NAV_DLL_ACT 1")  # an INT32 parameter
        _wait(lambda: v.params["NAV_DLL_ACT"] == 1.0, "int param set", 10)
        send("long DO_SET_MODE 1 3 0")  # PX4 Position
        _wait(lambda: v.commander.mode == Mode.POSITION, "mode change", 10)
        send("long DO_SET_MODE 1 4 3")  # PX4 Hold
        _wait(lambda: v.commander.mode == Mode.HOLD, "mode change", 10)
        send("arm throttle")
        _wait(lambda: v.commander.armed, "arming", 10)
        send("takeoff 10")  # MAVProxy sends 10 as AMSL: below home, so the vehicle uses MIS_TAKEOFF_ALT
        _wait(lambda: v.commander.state.z_m - world.ground_level_m > 3.5, "takeoff", 30)
        send("long DO_SET_MODE 1 4 6")  # PX4 Land
        _wait(lambda: not v.commander.armed, "land and auto-disarm", 60)
        assert v.commander.state.on_ground
        assert said("ARMED") and said("ACCEPTED")
    finally:
        mp.stop()
        v.stop()
