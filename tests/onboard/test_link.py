"""MavlinkVehicle against a minimal pymavlink autopilot on loopback (no sim_bridge needed)."""

import math
import os
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from hett_uav.onboard.link import (COMPANION_COMPONENT_ID, LinkError, LocalNedSetpoint, MavlinkVehicle,  # noqa: E402
                                   PX4_OFFBOARD, parse_signing_key)

mav = mavutil.mavlink
KEY = parse_signing_key("correct horse battery staple")


class MiniAutopilot:
    """Sends heartbeat / position / home at 50 Hz to the agent's port, ACKs commands, answers SIM_GF_MAP."""

    def __init__(self, agent_port, sim_param=True, signing_key=None):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{agent_port}", source_system=1, source_component=1)
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.sim_param = sim_param
        self.send_position = True
        self.received = []
        self.mode = 4 << 16 | 3 << 24
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        t0 = time.monotonic()
        while not self._stop.is_set():
            tb = int((time.monotonic() - t0) * 1000)
            m = self.conn.mav
            m.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1, self.mode, mav.MAV_STATE_STANDBY)
            if self.send_position:
                m.global_position_int_send(tb, int(52.4775e7), int(-1.902e7), 10000, 0, 0, 0, 0, 9000)
            m.home_position_send(int(52.4775e7), int(-1.902e7), 10000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
            while (msg := self.conn.recv_match(blocking=False)) is not None:
                self.received.append(msg)
                kind = msg.get_type()
                if kind == "COMMAND_LONG":
                    if msg.command == mav.MAV_CMD_DO_SET_MODE:
                        self.mode = int(msg.param2) << 16 | int(msg.param3) << 24
                    m.command_ack_send(msg.command, mav.MAV_RESULT_ACCEPTED)
                elif kind == "PARAM_REQUEST_READ":
                    pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
                    if self.sim_param and pid == "SIM_GF_MAP":
                        m.param_value_send(b"SIM_GF_MAP", 1.0, mav.MAV_PARAM_TYPE_REAL32, 1, 0)
                elif kind == "PARAM_SET":
                    m.param_value_send(msg.param_id.encode() if isinstance(msg.param_id, str) else msg.param_id,
                                       msg.param_value, mav.MAV_PARAM_TYPE_REAL32, 1, 0)
            time.sleep(0.02)

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.conn.close()


@pytest.fixture
def link():
    made = []

    def make(speedup=1.0, signing_key=None, **kw):
        v = MavlinkVehicle("udpin:127.0.0.1:0", speedup=speedup, signing_key=signing_key)
        ap = MiniAutopilot(v.local_port, signing_key=signing_key, **kw)
        made.append((v, ap))
        return v, ap

    yield make
    for v, ap in made:
        ap.close()
        v.close()


def test_ready_commands_and_setpoints(link):
    v, ap = link()
    t = v.wait_ready(10)
    assert t.lat_deg == pytest.approx(52.4775) and t.heading_rad == pytest.approx(math.radians(90))
    assert v.simulator_evidence(1.0) == "answers for simulator parameter SIM_GF_MAP"
    v.arm()
    assert v.set_param("MIS_TAKEOFF_ALT", 50.0) == 50.0
    v.set_mode(PX4_OFFBOARD)
    v.send_setpoint(LocalNedSetpoint(1.0, 2.0, -50.0, 0.5))
    v.statustext("hello")
    time.sleep(0.2)
    kinds = [m.get_type() for m in ap.received]
    assert "SET_POSITION_TARGET_LOCAL_NED" in kinds and "STATUSTEXT" in kinds
    hb = [m for m in ap.received if m.get_type() == "HEARTBEAT"]
    assert hb and hb[0].type == mav.MAV_TYPE_ONBOARD_CONTROLLER
    assert all(m.get_srcComponent() == COMPANION_COMPONENT_ID for m in ap.received)
    sp = next(m for m in ap.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    assert (sp.x, sp.y, sp.z, sp.type_mask) == pytest.approx((1.0, 2.0, -50.0, 2552))
    assert v.telemetry().custom_mode == PX4_OFFBOARD


def test_no_simulator_parameter_means_real(link):
    v, _ = link(sim_param=False)
    v.wait_ready(10)
    assert v.simulator_evidence(0.6) is None


def test_ages_are_sim_seconds(link):
    v, ap = link(speedup=10.0)
    v.wait_ready(10)
    ap.send_position = False
    time.sleep(0.25)
    age = v.telemetry().position_age_s
    assert 2.0 < age < 6.0  # 0.25 s wall at 10x is 2.5 s of sim time


def test_signed_link(link):
    v, ap = link(signing_key=KEY)
    v.wait_ready(10)
    v.arm()
    time.sleep(0.1)
    assert ap.received and all(m._signed for m in ap.received)


def test_bad_signing_key_length():
    with pytest.raises(LinkError, match="32 bytes"):
        MavlinkVehicle("udpin:127.0.0.1:0", signing_key=b"short").close()
