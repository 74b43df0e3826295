"""MavlinkVehicle against a minimal pymavlink autopilot on loopback (no sim_bridge needed)."""

import math
import os
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from hett_uav.onboard.link import (  # noqa: E402
    COMPANION_COMPONENT_ID,
    PX4_OFFBOARD,
    LinkError,
    LocalNedSetpoint,
    MavlinkVehicle,
    parse_signing_key,
)

mav = mavutil.mavlink
KEY = parse_signing_key("correct horse battery staple")


class MiniAutopilot:
    """Sends heartbeat / position / home / landed state / SYS_STATUS at 50 Hz to the agent's port, ACKs
    commands, answers SIM_GF_MAP, and GPS_GLOBAL_ORIGIN on request (when `origin` is set)."""

    def __init__(self, agent_port, sim_param=True, signing_key=None, sysid=1, home_xyz=(0.0, 0.0, 0.0),
                 origin=(52.4775, -1.902, 10.0), prearm=True):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{agent_port}", source_system=sysid,
                                               source_component=1)
        self.home_xyz, self.origin, self.prearm = home_xyz, origin, prearm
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
            m.home_position_send(int(52.4775e7), int(-1.902e7), 10000, *self.home_xyz, [1, 0, 0, 0], 0, 0, 0)
            m.extended_sys_state_send(0, mav.MAV_LANDED_STATE_ON_GROUND)
            sensors = 0x300402F  # what PX4 SIH reports present; the prearm bit comes in health only
            m.sys_status_send(sensors, sensors, sensors | (0x10000000 if self.prearm else 0), 0, 0, 0, 0, 0, 0, 0,
                              0, 0, 0)
            while (msg := self.conn.recv_match(blocking=False)) is not None:
                self.received.append(msg)
                kind = msg.get_type()
                if kind == "COMMAND_LONG":
                    if msg.command == mav.MAV_CMD_DO_SET_MODE:
                        self.mode = int(msg.param2) << 16 | int(msg.param3) << 24
                    if msg.command == mav.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == 49:
                        if self.origin is None:
                            m.command_ack_send(msg.command, mav.MAV_RESULT_DENIED)
                            continue
                        scaled = (int(round(v * f)) for v, f in zip(self.origin, (1e7, 1e7, 1e3), strict=True))
                        m.gps_global_origin_send(*scaled, 0)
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
    deadline = time.monotonic() + 10.0
    while not ({"SET_POSITION_TARGET_LOCAL_NED", "STATUSTEXT"} <= {m.get_type() for m in ap.received}
               and v.telemetry().custom_mode == PX4_OFFBOARD):  # the heartbeat after the mode change too
        assert time.monotonic() < deadline, ([m.get_type() for m in ap.received], v.telemetry().custom_mode)
        time.sleep(0.01)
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
    w0 = time.monotonic()
    ap.send_position = False
    time.sleep(0.25)
    w1 = time.monotonic()
    age = v.telemetry().position_age_s
    w2 = time.monotonic()
    # 10x the wall seconds since the positions stopped (0.25 s wall is 2.5 s sim), however long that took;
    # the margins: a position in flight as they stopped, and the last one's own age then
    assert 10.0 * (w1 - w0) - 2.0 < age < 10.0 * (w2 - w0) + 2.0, (age, w1 - w0, w2 - w0)


def test_signed_link(link):
    v, ap = link(signing_key=KEY)
    v.wait_ready(10)
    v.arm()
    time.sleep(0.1)
    assert ap.received and all(m._signed for m in ap.received)


def test_bad_signing_key_length():
    with pytest.raises(LinkError, match="32 bytes"):
        MavlinkVehicle("udpin:127.0.0.1:0", signing_key=b"short").close()


def _commands(ap, cmd):
    return [m for m in ap.received if m.get_type() == "COMMAND_LONG" and m.command == cmd]


def test_origin_is_gps_global_origin_not_home(link):
    """Home moved 40 m north, 30 m east of where the estimator started: the origin is where it started."""
    v, ap = link(home_xyz=(40.0, 30.0, -2.0), origin=(52.47, -1.91, 12.0))
    t = v.wait_ready(10)
    assert t.origin_source == "GPS_GLOBAL_ORIGIN"
    assert t.origin_wgs84 == pytest.approx((52.47, -1.91, 12.0))
    assert (t.home_north_m, t.home_east_m, t.home_down_m) == (40.0, 30.0, -2.0)
    asked = {int(m.param1) for m in _commands(ap, mav.MAV_CMD_REQUEST_MESSAGE)}
    assert 49 in asked  # not streamed: requested


def test_origin_from_home_xyz_without_gps_global_origin(link):
    from hett_uav.citynav.geo import NedFrame

    v, _ap = link(home_xyz=(40.0, 30.0, -2.0), origin=None)
    t = v.wait_ready(10)
    assert t.origin_source == "HOME_POSITION x/y/z"
    # home is at (40, 30, -2) in the origin's frame
    n, e, d = NedFrame(*t.origin_wgs84).wgs84_to_ned(52.4775, -1.902, 10.0)
    assert (n, e, d) == pytest.approx((40.0, 30.0, -2.0), abs=0.01)


def test_streams_are_requested_with_set_message_interval(link):
    v, ap = link()
    v.wait_ready(10)
    asked = {int(m.param1): m.param2 for m in _commands(ap, mav.MAV_CMD_SET_MESSAGE_INTERVAL)}
    assert asked[mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(50000)  # 20 Hz
    assert {mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_HOME_POSITION,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE} <= set(asked)
    assert v.stream_requests["ATTITUDE"] == "accepted"


def test_failing_prearm_checks_mean_not_ready(link):
    v, ap = link(prearm=False)
    with pytest.raises(LinkError, match="pre-arm checks passed"):
        v.wait_ready(3)
    ap.prearm = True
    assert v.wait_ready(5).prearm_ok


def test_system_id_is_the_first_autopilot_heard(link):
    """PX4 SITL instance N is system N + 1: commands go to the system that spoke, and ours follows it."""
    v, ap = link(sysid=8)
    v.wait_ready(10)
    v.arm()
    assert v.target_system == 8
    arm = _commands(ap, mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert arm and arm[0].target_system == 8 and arm[0].get_srcSystem() == 8


def test_the_autopilots_statustext_is_kept_and_a_companions_is_not(link):
    """The agent tells a failsafe from an operator by what the autopilot (component 1) announced."""
    v, ap = link()
    v.wait_ready(10)
    ap.conn.mav.statustext_send(mav.MAV_SEVERITY_CRITICAL, b"Failsafe: offboard lost, RTL")
    other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{v.local_port}", source_system=1, source_component=191)
    other.mav.statustext_send(mav.MAV_SEVERITY_INFO, b"not the autopilot")
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not v.recent_texts(10.0):
        time.sleep(0.02)
    time.sleep(0.2)
    other.close()
    assert v.recent_texts(10.0) == ["Failsafe: offboard lost, RTL"]
    assert v.recent_texts(0.0) == []
