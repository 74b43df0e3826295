"""The agent's stage messages on MAVProxy's console, and PX4 mode changes from it, as docs/onboard.md says.

MAVProxy 1.8.75 takes the component of the first autopilot heartbeat as its target component and then
prints STATUSTEXT only from that component (1), so a companion's messages (component 191, forwarded by the
vehicle as PX4 forwards them) stay hidden unless MAVProxy starts with `--target-system 1
--target-component 0`. Its `mode NAME` fails on every PX4 vehicle (it hands the mode table's tuple to
DO_SET_MODE); `long DO_SET_MODE 1 MAIN SUB` is the PX4 way and works."""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from pathlib import Path

import pytest
from sim_helpers import MAVPROXY, free_port, wait_for

from sim_bridge.commander import Mode
from sim_bridge.vehicle import SimVehicle, VehicleConfig

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]


@pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy (mavproxy.py) not installed")
def test_companion_statustext_and_px4_modes_on_the_mavproxy_console(world, tmp_path):
    api, gcs = free_port(), free_port()
    v = SimVehicle(VehicleConfig(world=world, speedup=2.0, api_port=api, gcs_port=gcs, camera_port=None))
    v.start()
    companion = mavutil.mavlink_connection(f"udpin:127.0.0.1:{api}", source_system=1, source_component=191)
    stop = threading.Event()

    def beat():
        mav = mavutil.mavlink
        while not stop.wait(0.2):
            companion.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            companion.mav.statustext_send(mav.MAV_SEVERITY_NOTICE, b"HETT: stage coarse (step 0)")
            while companion.recv_match(blocking=False) is not None:
                pass

    proc = subprocess.Popen([MAVPROXY, f"--master=udpin:127.0.0.1:{gcs}", "--target-system", "1",
                             "--target-component", "0", "--cmd=set param_ftp false", "--nowait",
                             f"--state-basedir={tmp_path}"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    beater = threading.Thread(target=beat, daemon=True)
    said = lambda pattern: any(re.search(pattern, ln) for ln in list(lines))  # noqa: E731
    try:
        beater.start()
        assert wait_for(lambda: said(r"AP: HETT: stage coarse \(step 0\)"), 40), lines[-20:]
        time.sleep(1.0)
        proc.stdin.write("long DO_SET_MODE 1 3 0\n")  # PX4 Position
        proc.stdin.flush()
        assert wait_for(lambda: v.commander.mode == Mode.POSITION, 15), lines[-20:]
        proc.stdin.write("long DO_SET_MODE 1 4 3\n")  # PX4 Hold (AUTO_LOITER)
        proc.stdin.flush()
        assert wait_for(lambda: v.commander.mode == Mode.HOLD, 15), lines[-20:]
        assert wait_for(lambda: said(r"Mode LOITER"), 10)
    finally:
        stop.set()
        beater.join(2)
        try:
            proc.stdin.write("exit\n")
            proc.stdin.flush()
            proc.wait(10)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait(5)
        companion.close()
        v.stop()
