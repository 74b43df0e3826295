"""Client scenarios run unchanged against sim_bridge and against PX4 SIH, and what they observe.

Each scenario drives one started vehicle (tests/conformance/vehicles.py) the way a client would and
returns its observations: a dict of named, comparable values (ACK results, mode sequences, STATUSTEXT
severities, parameter encodings, timings as ratios of the vehicle's own timeout, message sets and
rates). `compare` puts the two vehicles' observations side by side: a key matches, or differs with a
reason listed in DELIBERATE (shown in docs/sim_bridge.md), or it is a conformance bug.

Every scenario leaves the vehicle landed, disarmed and in Hold, so they can share one vehicle each.
"""

from __future__ import annotations

import asyncio
import math
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from client import NAN7, RESULT_NAMES, Client, mode_name, param_int

from hett_uav import px4


@dataclass(frozen=True)
class Near:
    """A measured number that matches another within a relative tolerance (rates, ratios)."""

    value: float
    rel: float = 0.35

    def __eq__(self, other) -> bool:
        if not isinstance(other, Near):
            return NotImplemented
        a, b = self.value, other.value
        return abs(a - b) <= max(self.rel, other.rel) * max(abs(a), abs(b), 1e-9)

    def __hash__(self) -> int:
        return hash(round(self.value))

    def __repr__(self) -> str:
        return f"{self.value:.3g}"


@dataclass(frozen=True)
class Scenario:
    name: str
    client: str
    about: str
    run: Callable


SCENARIOS: dict[str, Scenario] = {}


def scenario(name: str, client: str, about: str):
    def wrap(fn):
        SCENARIOS[name] = Scenario(name, client, about, fn)
        return fn
    return wrap


#: (scenario, key) -> why sim_bridge differs from PX4 there on purpose. compare() fails on any other
#: difference, and on an entry here whose values have come to agree (so this list stays true).
DELIBERATE: dict[tuple[str, str], str] = {
    ("identity", "autopilot_version.capabilities"):
        "sim_bridge has no MAVFTP, fence/rally plans or flight termination, so it does not claim them; it "
        "claims SET_POSITION_TARGET_GLOBAL_INT, which its Offboard takes (PX4 takes it too, unclaimed)",
    ("identity", "sys_status.geofence(present, enabled, healthy)"):
        "sim_bridge always has a fence (the map box) and reports it healthy while inside; PX4 without a "
        "fence reports no geofence bit, which MAVProxy 1.8.75 shows as 'fence breach'",
    ("mavproxy", "fence_breach_warning"):
        "see identity / sys_status.geofence: MAVProxy warns 'fence breach' when the geofence bit is absent",
    ("link_api", "message_set"):
        "PX4 also streams sensor and estimator internals (HIGHRES_IMU, ODOMETRY, ESTIMATOR_STATUS, "
        "ALTITUDE, VIBRATION, SERVO_OUTPUT_RAW, OPEN_DRONE_ID_*, EVENT, ...); sim_bridge has no such "
        "sensors, only the messages clients fly by",
    ("link_gcs", "message_set"):
        "as on the API link: PX4's sensor and estimator internals have no counterpart in sim_bridge",
    ("link_api", "ATTITUDE_hz"):
        "PX4 streams ATTITUDE at 100 Hz on the onboard link; sim_bridge steps at 50 Hz and sends 20 Hz",
    ("link_gcs", "GLOBAL_POSITION_INT_hz"):
        "PX4 SITL's startup script asks 50 Hz on its GCS link; sim_bridge sends ground stations 5 Hz "
        "(enough for a map) so that a 20x run stays cheap; SET_MESSAGE_INTERVAL raises it",
    ("link_gcs", "LOCAL_POSITION_NED_hz"):
        "PX4 SITL asks 50 Hz on its GCS link; sim_bridge sends 1 Hz there (SET_MESSAGE_INTERVAL raises it)",
    ("link_gcs", "ATTITUDE_hz"):
        "PX4 SITL asks 50 Hz on its GCS link; sim_bridge sends 20 Hz there",
    ("params", "COM_OBL_RC_ACT.value"):
        "PX4's default 0 (Position) needs RC sticks, which sim_bridge has not; it defaults to 5 (Hold)",
    ("params", "COM_OF_LOSS_T.value"):
        "PX4 SITL's startup script multiplies COM_OF_LOSS_T by the speed factor (keeping it 1 s of wall "
        "time); sim_bridge keeps PX4's 1 s of sim time and adds SIM_OF_LOSS_WALL of wall time instead",
    ("params", "COM_DL_LOSS_T.value"):
        "PX4 SITL's startup script multiplies COM_DL_LOSS_T (10 s) by the speed factor; sim_bridge "
        "keeps 10 s of sim time",
    ("params", "set_out_of_range"):
        "PX4 stores any value a client sets; sim_bridge refuses values outside a parameter's range "
        "(answering with the value kept and a STATUSTEXT), so a typo cannot fly",
    ("commands", "set_mode_unknown"):
        "PX4 ACKs an unknown main mode as ACCEPTED and stays where it is; sim_bridge answers DENIED with "
        "a STATUSTEXT, so a client with a wrong mode number learns it",
    ("commands", "set_mode_unknown.text"):
        "see set_mode_unknown: sim_bridge says why it refused",
    ("link_gcs", "common_messages_missing"):
        "PX4 sends SYSTEM_TIME on its onboard link only; sim_bridge sends its sim clock to ground stations "
        "too, so a ground-side tool (an external camera, a log) can see how fast sim time runs",
    ("params", "GF_MAX_VER_DIST.value"):
        "PX4 has no fence until one is set; sim_bridge's map is a city block with edges, so its default "
        "fence is the map box (SIM_GF_MAP) and a 120 m ceiling",
    ("mission_protocol", "upload_unsupported_item.ack"):
        "PX4 stores any mission item and checks feasibility when the mission starts; sim_bridge refuses an "
        "item it cannot fly at upload (MAV_MISSION_UNSUPPORTED), so the client learns it at once",
    ("udp_peers", "second_peer_gets_telemetry"):
        "PX4 answers only the first address that writes to a UDP link; sim_bridge answers every peer, "
        "so an agent, a ground station and a script can share one link",
}


def compare(sim: dict, px4_obs: dict, name: str) -> list[dict]:
    """Rows of one scenario: key, both values, status (match / deliberate / DIFFERS / stale)."""
    rows = []
    for key in list(dict.fromkeys([*px4_obs, *sim])):
        a, b = sim.get(key, "(absent)"), px4_obs.get(key, "(absent)")
        why = DELIBERATE.get((name, key))
        same = a == b
        status = "match" if same and not why else "deliberate" if why and not same else \
            "stale deliberate" if why else "DIFFERS"
        rows.append({"scenario": name, "key": key, "sim_bridge": a, "px4": b, "status": status, "why": why or ""})
    return rows


# ---------------------------------------------------------------------------------------------- helpers
#: commands of the `commands` scenario after which a STATUSTEXT is compared (elsewhere PX4's unrelated
#: chatter, e.g. a sensor warning, would make the comparison a coin toss)
_TEXT_EXPECTED = ("land_when_landed", "rtl_when_landed", "mission_start_without_mission",
                  "arm_in_offboard_without_setpoint", "arm_in_position_without_sticks", "set_mode_unknown")
_SEVERITY_ORDER = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")


def _most_severe(texts: list[tuple[str, str]]) -> str:
    sevs = [sev for sev, _ in texts if sev in _SEVERITY_ORDER]
    return min(sevs, key=_SEVERITY_ORDER.index) if sevs else "(none)"

def _hold_landed(c: Client) -> None:
    """Back to the starting state: landed, disarmed, Hold."""
    if c.armed:
        c.command(21)
        c.wait_disarmed(90)
    if not c.modes or c.modes[-1] != "HOLD":
        c.set_mode(px4.HOLD)
        c.wait_mode("HOLD", 5)


def _severity_of(c: Client, t0: float, pattern: str) -> str:
    for sev, text in c.texts_since(t0):
        if re.search(pattern, text, re.I):
            return sev
    return "(none)"


def _take_off(c: Client, alt_m: float | None = None) -> bool:
    """Arm and take off with NaN params (MIS_TAKEOFF_ALT); True once at altitude."""
    c.wait_armable(30)
    if c.command(400, 1) != "ACCEPTED" or c.command(22, *NAN7) != "ACCEPTED":
        return False
    target_mm = 1000 * (alt_m or 2.5) - 400
    return c.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > target_mm, 40) is not None


# ---------------------------------------------------------------------------------------------- scenarios
@scenario("identity", "pymavlink", "HEARTBEAT fields, AUTOPILOT_VERSION on request, home on request")
def identity(v) -> dict:
    c = Client(v)
    try:
        hb = c.wait_heartbeat()
        obs = {"heartbeat.type": hb.type, "heartbeat.autopilot": hb.autopilot,
               "heartbeat.custom_mode_flag": bool(hb.base_mode & 1), "heartbeat.armed": bool(hb.base_mode & 128),
               "heartbeat.mode_at_boot": mode_name(hb.custom_mode), "heartbeat.system_status": hb.system_status,
               "heartbeat.mavlink_version": hb.mavlink_version, "heartbeat.component": hb.get_srcComponent()}
        t0 = time.monotonic()
        obs["request_message(AUTOPILOT_VERSION)"] = c.command(512, 148)
        av = c.seen_since("AUTOPILOT_VERSION", t0) or c.wait("AUTOPILOT_VERSION", timeout_s=10)
        names = {b: e.name.replace("MAV_PROTOCOL_CAPABILITY_", "") for b, e in _capability_enum().items()
                 if b < 1 << 20}
        caps = av.capabilities if av else 0
        obs["autopilot_version.capabilities"] = sorted(n for b, n in names.items() if caps & b)
        for shared in ("PARAM_ENCODE_BYTEWISE", "MISSION_INT", "COMMAND_INT", "MAVLINK2"):
            obs[f"capability.{shared}"] = shared in obs["autopilot_version.capabilities"]
        t0 = time.monotonic()
        obs["get_home_position"] = c.command(410)
        home = c.seen_since("HOME_POSITION", t0) or c.wait("HOME_POSITION", timeout_s=5)
        obs["home_position.sent"] = home is not None
        st = c.must("SYS_STATUS")
        fence = 1 << 20
        obs["sys_status.geofence(present, enabled, healthy)"] = (
            bool(st.onboard_control_sensors_present & fence), bool(st.onboard_control_sensors_enabled & fence),
            bool(st.onboard_control_sensors_health & fence))
        return obs
    finally:
        c.close()


#: (message id, name) of the messages the request_message scenario asks for
_REQUESTED = ((148, "AUTOPILOT_VERSION"), (242, "HOME_POSITION"), (49, "GPS_GLOBAL_ORIGIN"))


@scenario("request_message", "pymavlink", "MAV_CMD_REQUEST_MESSAGE: the requested message and the ACK, in wire order")
def request_message(v) -> dict:
    c = Client(v)
    try:
        c.wait_heartbeat()
        obs = {}
        for msg_id, kind in _REQUESTED:
            n0 = len(c.log)
            c.conn.mav.command_long_send(c.target, 1, 512, 0, msg_id, 0, 0, 0, 0, 0, 0)
            ack = c.wait("COMMAND_ACK", lambda m: m.command == 512, 4.0)
            c.pump(c.wall_s(1.0))
            log = [m for _, m in c.log[n0:] if m.get_srcComponent() == 1]
            if ack is None:
                obs[f"{kind}.order"] = "no ack"
                continue
            i = next(j for j, m in enumerate(log) if m is ack)
            before = any(m.get_type() == kind for m in log[:i])
            after = any(m.get_type() == kind for m in log[i + 1:])
            obs[f"{kind}.result"] = RESULT_NAMES.get(ack.result, str(ack.result))
            obs[f"{kind}.order"] = "message, ack" if before else "ack, message" if after else "ack only"
        return obs
    finally:
        c.close()


#: how much of the boot both vehicles' boot listeners cover (PX4 turns to the relay once it is ready, at
#: about 4 s of its time at speed 4)
_BOOT_WINDOW_MS = 3500


@scenario("origin_unasked", "pymavlink", "GPS_GLOBAL_ORIGIN unasked from boot: how often, when; its time_usec later")
def origin_unasked(v) -> dict:
    if not v.boot.done.wait(180):
        raise AssertionError(f"{v.name}: the boot listener did not finish")
    boot = [(t, m) for t, m in v.boot.messages if t <= _BOOT_WINDOW_MS]
    if not boot or boot[-1][0] < _BOOT_WINDOW_MS - 500:
        raise AssertionError(f"{v.name}: boot messages reach only {boot[-1][0] if boot else 0} ms")
    origins = [(t, m) for t, m in boot if m.get_type() == "GPS_GLOBAL_ORIGIN"]
    obs = {"unasked_in_first_3.5s": len(origins),
           "first_unasked_within_3s_of_boot": bool(origins) and origins[0][0] <= 3000}
    c = Client(v)
    try:
        c.wait_heartbeat()
        n0 = len(c.log)
        c.pump(c.wall_s(5.0))
        obs["streamed_later"] = any(m.get_type() == "GPS_GLOBAL_ORIGIN" for _, m in c.log[n0:])
        t0 = time.monotonic()
        c.conn.mav.command_long_send(c.target, 1, 512, 0, 49, 0, 0, 0, 0, 0, 0)
        c.wait("COMMAND_ACK", lambda m: m.command == 512, 4.0)
        asked = c.seen_since("GPS_GLOBAL_ORIGIN", t0) or c.wait("GPS_GLOBAL_ORIGIN", timeout_s=2.0)
        if origins and asked is not None:
            first = origins[0][1]
            obs["asked.same_origin"] = (asked.latitude, asked.longitude, asked.altitude) == (
                first.latitude, first.longitude, first.altitude)
            obs["asked.time_usec_is_when_set"] = asked.time_usec == first.time_usec
        return obs
    finally:
        c.close()


def _capability_enum() -> dict:
    from pymavlink import mavutil

    return mavutil.mavlink.enums["MAV_PROTOCOL_CAPABILITY"]


_COMMON_MSGS = ("HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
                "ATTITUDE", "ATTITUDE_QUATERNION", "GPS_RAW_INT", "BATTERY_STATUS", "VFR_HUD", "HOME_POSITION",
                "MISSION_CURRENT", "POSITION_TARGET_LOCAL_NED", "SYSTEM_TIME")


def _link(v, link: str) -> dict:
    """Messages on one link over 3 wall s, with rates per sim second (from time_boot_ms)."""
    c = Client(v, link)
    try:
        c.wait_heartbeat()
        n0 = len(c.log)
        c.pump(3.0)
        msgs = [m for _, m in c.log[n0:] if m.get_srcComponent() == 1]
        boot = [m.time_boot_ms for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
        span_s = (boot[-1] - boot[0]) / 1000.0 if len(boot) > 1 else 3.0 * v.speed
        counts: dict[str, int] = {}
        for m in msgs:
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        obs = {"message_set": sorted(k for k in counts if not k.startswith("UNKNOWN"))}
        obs["common_messages_missing"] = sorted(k for k in _COMMON_MSGS if k not in counts)
        for k in ("HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "SYS_STATUS",
                  "EXTENDED_SYS_STATE"):
            obs[f"{k}_hz"] = Near(counts.get(k, 0) / span_s, 0.4)
        return obs
    finally:
        c.close()


@scenario("link_api", "pymavlink", "message set and rates on the onboard (API) link")
def link_api(v) -> dict:
    return _link(v, "api")


@scenario("link_gcs", "pymavlink", "message set and rates on the ground-station link")
def link_gcs(v) -> dict:
    return _link(v, "gcs")


#: Parameters both vehicles have, with their MAVLink type (6 INT32, 9 REAL32).
SHARED_PARAMS = ("MIS_TAKEOFF_ALT", "MPC_XY_CRUISE", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN",
                 "MPC_ACC_HOR", "MPC_LAND_SPEED", "NAV_ACC_RAD", "COM_OF_LOSS_T", "COM_OBL_RC_ACT",
                 "COM_DL_LOSS_T", "NAV_DLL_ACT", "COM_DISARM_LAND", "COM_DISARM_PRFLT", "GF_ACTION",
                 "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "COM_LOW_BAT_ACT", "RTL_RETURN_ALT", "RTL_DESCEND_ALT",
                 "MAV_SYS_ID")


@scenario("params", "pymavlink", "parameter types, INT32 bytewise encoding, set/read back, shared defaults")
def params(v) -> dict:
    c = Client(v)
    obs: dict = {}
    try:
        c.wait_heartbeat()
        for name in SHARED_PARAMS:
            m = c.param_read(name)
            if m is None:
                obs[f"{name}.value"] = "(no reply)"
                continue
            obs[f"{name}.type"] = {6: "INT32", 9: "REAL32"}.get(m.param_type, str(m.param_type))
            value = param_int(m) if m.param_type == 6 else round(m.param_value, 3)
            if name == "MAV_SYS_ID":
                value = "equals the heartbeat's sysid" if value == v.sysid else value
            obs[f"{name}.value"] = value
        m = c.param_read("COM_OBL_RC_ACT")
        obs["int32_float_field_is_bytewise"] = m is not None and m.param_value != float(param_int(m)) or \
            (m is not None and param_int(m) == 0)
        m = c.param_set("NAV_DLL_ACT", 0, int32=True)
        obs["set_int32_bytewise.echo"] = None if m is None else (m.param_type, param_int(m))
        old = c.param_read("MIS_TAKEOFF_ALT").param_value
        m = c.param_set("MIS_TAKEOFF_ALT", 3.5, int32=False)
        obs["set_real32.echo"] = None if m is None else (m.param_type, round(m.param_value, 3))
        c.param_set("MIS_TAKEOFF_ALT", old, int32=False)
        obs["read_unknown_name"] = "no reply" if c.param_read("NO_SUCH_PARAM", 2.0, 1) is None else "answered"
        m = c.param_set("COM_DISARM_PRFLT", 1000.0, int32=False)
        obs["set_out_of_range"] = "kept old value" if m is not None and m.param_value != 1000.0 else "stored"
        c.param_set("COM_DISARM_PRFLT", 10.0, int32=False)
        c.conn.mav.param_request_list_send(v.sysid, 1)
        first = c.wait("PARAM_VALUE", timeout_s=3)
        obs["request_list.answers"] = first is not None and first.param_count > 0
        return obs
    finally:
        c.close()


@scenario("commands", "pymavlink", "COMMAND_ACK results and modes of commands sent on the ground")
def commands(v) -> dict:
    c = Client(v)
    obs: dict = {}
    try:
        c.wait_heartbeat()
        c.wait_armable(30)

        def then_mode(label: str, *args, settle_s: float = 1.5) -> None:
            t0, n0 = time.monotonic(), len(c.modes)
            obs[label] = c.command(*args)
            c.pump(c.wall_s(settle_s))
            c.pump_heartbeats(2)  # a heartbeat late under load is still this command's, not the next one's
            # the mode the command led to (PX4 may move on at once, e.g. Return on the ground -> Hold)
            obs[f"{label}.mode"] = c.modes[n0] if len(c.modes) > n0 else c.modes[-1] if c.modes else "?"
            if label in _TEXT_EXPECTED:
                obs[f"{label}.text"] = _most_severe(c.texts_since(t0))

        then_mode("unsupported_command(31000)", 31000)
        then_mode("disarm_when_disarmed", 400, 0)
        then_mode("land_when_landed", 21)
        then_mode("set_mode_hold", 176, *px4.HOLD.do_set_mode_params())
        then_mode("rtl_when_landed", 20)
        then_mode("set_mode_hold_2", 176, *px4.HOLD.do_set_mode_params())
        then_mode("mission_start_without_mission", 300, 0, 0)
        then_mode("set_mode_offboard_without_setpoint", 176, *px4.OFFBOARD.do_set_mode_params())
        then_mode("arm_in_offboard_without_setpoint", 400, 1)
        then_mode("set_mode_unknown", 176, 1, 9, 0)
        then_mode("set_mode_position", 176, *px4.POSITION.do_set_mode_params())
        then_mode("arm_in_position_without_sticks", 400, 1)
        then_mode("set_mode_mission_without_mission", 176, *px4.MISSION.do_set_mode_params())
        then_mode("set_mode_hold_3", 176, *px4.HOLD.do_set_mode_params())
        obs["set_message_interval(GPS_RAW_INT 2 Hz)"] = c.command(511, 24, 500000)
        obs["request_message(HOME_POSITION)"] = c.command(512, 242)
        return obs
    finally:
        _hold_landed(c)
        c.close()


@scenario("takeoff_land", "pymavlink", "arm, takeoff (NaN params), land, auto-disarm: modes, states, texts")
def takeoff_land(v) -> dict:
    c = Client(v)
    obs: dict = {}
    try:
        c.wait_heartbeat()
        c.wait_armable(30)
        t0 = time.monotonic()
        m0 = len(c.modes)
        obs["arm"] = c.command(400, 1)
        obs["takeoff(NaN)"] = c.command(22, *NAN7)
        alt = c.param_read("MIS_TAKEOFF_ALT").param_value
        up = c.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 1000 * alt - 300, 40)
        obs["reached_MIS_TAKEOFF_ALT"] = up is not None
        c.pump(c.wall_s(3.0))
        top = c.must("GLOBAL_POSITION_INT").relative_alt / 1000.0
        obs["hover_alt_minus_MIS_TAKEOFF_ALT_m"] = round(top - alt)
        obs["land"] = c.command(21)
        tl = time.monotonic()
        landed = c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 1, 60)
        t_landed = c.boot_s
        obs["disarmed_after_landing"] = c.wait_disarmed(30)
        delay = c.boot_s - t_landed
        disarm_t = c.param_read("COM_DISARM_LAND").param_value
        obs["auto_disarm_delay/COM_DISARM_LAND"] = Near(delay / disarm_t if landed else 0.0, 0.6)
        c.pump(c.wall_s(1.5))
        obs["modes"] = c.modes[max(m0 - 1, 0):]
        states = [m.landed_state for _, m in c.log if m.get_type() == "EXTENDED_SYS_STATE"]
        obs["landed_states"] = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
        obs["text.armed"] = _severity_of(c, t0, r"^armed")
        obs["text.landing_detected"] = _severity_of(c, tl, r"landing detected")
        obs["text.disarmed"] = _severity_of(c, tl, r"^disarmed")
        return obs
    finally:
        _hold_landed(c)
        c.close()


@scenario("offboard", "pymavlink", "offboard entry on one setpoint, streaming, loss failsafe (COM_OBL_RC_ACT=4)")
def offboard(v) -> dict:
    c = Client(v)
    obs: dict = {}
    try:
        c.wait_heartbeat()
        act = c.param_read("COM_OBL_RC_ACT")
        c.param_set("COM_OBL_RC_ACT", 4, int32=True)
        loss_t = c.param_read("COM_OF_LOSS_T").param_value
        obs["took_off"] = _take_off(c)
        c.pump(c.wall_s(1.0))
        lp = c.must("LOCAL_POSITION_NED")
        c.setpoint_local(lp.x, lp.y, lp.z)
        t_sp = c.boot_s
        c.pump(c.wall_s(0.1))  # PX4's commander sees the setpoint at its next check (a few ms of sim)
        obs["one_setpoint_then_offboard"] = c.set_mode(px4.OFFBOARD)
        obs["heartbeat_shows_offboard"] = c.wait_mode("OFFBOARD", 3)
        obs["offboard_within_1.5s_sim_of_the_setpoint"] = c.boot_s - t_sp < 1.5
        # stream at 20 Hz wall (MAVSDK's rate) to 6 m north, until there: at most 12 s on the vehicle's clock
        # (a loaded host slows PX4 below its speed factor), with a wall backstop of four times that
        t_go, end = c.boot_s, time.monotonic() + 4 * c.wall_s(12.0)
        there = False
        while time.monotonic() < end and c.boot_s - t_go < 12.0 and not there:
            c.setpoint_local(lp.x + 6.0, lp.y, lp.z)
            q = c.wait("LOCAL_POSITION_NED", timeout_s=0.0, sim=False)
            there = q is not None and math.hypot(q.x - lp.x - 6.0, q.y - lp.y) < 1.0 and abs(q.z - lp.z) < 1.0
            c.pump(0.05)
        obs["flew_setpoint_within_1m"] = there
        for _ in range(int(c.wall_s(1.0) / 0.05)):  # a second more of stream: still Offboard
            c.setpoint_local(lp.x + 6.0, lp.y, lp.z)
            c.pump(0.05)
        obs["still_offboard_while_streaming"] = c.modes[-1] == "OFFBOARD"
        t_stop, w_stop = c.boot_s, time.monotonic()
        m0 = len(c.modes)
        left = c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and mode_name(m.custom_mode) != "OFFBOARD",
                      loss_t + 10)
        obs["loss_after/COM_OF_LOSS_T"] = Near((c.boot_s - t_stop) / loss_t if left else 0.0, 0.35)
        obs["failsafe_system_status"] = left.system_status if left else None
        obs["text.failsafe"] = _severity_of(c, w_stop, r"failsafe")
        c.wait_disarmed(60)
        c.pump(c.wall_s(1.5))
        obs["modes_after_loss"] = c.modes[m0:]
        c.param_set("COM_OBL_RC_ACT", param_int(act), int32=True)
        return obs
    finally:
        _hold_landed(c)
        c.close()


@scenario("mission_protocol", "pymavlink", "mission upload / download / clear handshakes and their results")
def mission_protocol(v) -> dict:
    c = Client(v)
    obs: dict = {}
    try:
        c.wait_heartbeat()
        home = c.wait("HOME_POSITION", timeout_s=10) or c.must("GLOBAL_POSITION_INT")
        lat, lon = home.latitude if hasattr(home, "latitude") else home.lat, \
            home.longitude if hasattr(home, "longitude") else home.lon
        mav = c.conn.mav
        mav.mission_clear_all_send(v.sysid, 1, 0)
        ack = c.wait("MISSION_ACK", timeout_s=8)
        obs["clear_all.ack"] = None if ack is None else ack.type
        items = [(22, 0, 0, 10.0), (16, 200, 0, 10.0), (16, 200, 200, 12.0), (21, 0, 200, 0.0)]
        mav.mission_count_send(v.sysid, 1, len(items), 0)
        obs["upload.ack"] = "none within 20 s"
        asked = []  # (kind, seq) in order; a request repeated by a retry timer counts once
        deadline = time.monotonic() + 20.0  # PX4 re-asks every 250 ms of sim time; answer each until the ACK
        while time.monotonic() < deadline:
            r = c.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], timeout_s=8)
            if r is None or r.get_type() == "MISSION_ACK":
                obs["upload.ack"] = None if r is None else r.type
                break
            if not asked or asked[-1] != (r.get_type(), r.seq):
                asked.append((r.get_type(), r.seq))
            cmd, dn, de, alt = items[r.seq]
            mav.mission_item_int_send(v.sysid, 1, r.seq, 6, cmd, int(r.seq == 0), 1, 0, 0, 0, math.nan,
                                      lat + dn, lon + de, alt, 0)
        obs["upload.requests"] = asked
        cur = c.wait("MISSION_CURRENT", timeout_s=8)
        obs["mission_current.total_after_upload"] = getattr(cur, "total", None)
        mav.mission_request_list_send(v.sysid, 1, 0)
        cnt = c.wait("MISSION_COUNT", timeout_s=8)
        obs["download.count"] = None if cnt is None else cnt.count
        back = []
        for seq in range(cnt.count if cnt else 0):
            mav.mission_request_int_send(v.sysid, 1, seq, 0)
            it = c.wait("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s, 8)
            back.append(None if it is None else (it.command, it.frame, it.x - lat, it.y - lon, round(it.z, 2)))
        mav.mission_ack_send(v.sysid, 1, 0, 0)
        obs["download.items"] = back
        mav.mission_count_send(v.sysid, 1, 1, 0)
        r = c.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST"], timeout_s=8)
        if r is not None:  # an item no vehicle here flies: 5000 (NAV_FENCE_RETURN_POINT) in a mission
            mav.mission_item_int_send(v.sysid, 1, 0, 6, 5000, 0, 1, 0, 0, 0, 0, lat, lon, 10.0, 0)
        ack = c.wait("MISSION_ACK", timeout_s=8)
        obs["upload_unsupported_item.ack"] = None if ack is None else ack.type
        # drain what the last transfer may still send (a resent request or ACK on a loaded host), so the ACK
        # waited for is the clear's; a count read before the clear took effect is read once more, 1 s later
        c.pump(c.wall_s(0.5))
        mav.mission_clear_all_send(v.sysid, 1, 0)
        c.wait("MISSION_ACK", timeout_s=8)
        cnt = None
        for attempt in range(2):
            if attempt:
                mav.mission_ack_send(v.sysid, 1, 0, 0)
                c.pump(c.wall_s(1.0))
            mav.mission_request_list_send(v.sysid, 1, 0)
            cnt = c.wait("MISSION_COUNT", timeout_s=8)
            if cnt is not None and cnt.count == 0:
                break
        obs["download_after_clear.count"] = None if cnt is None else cnt.count
        if cnt is not None and cnt.count == 0:
            pass
        else:
            mav.mission_ack_send(v.sysid, 1, 0, 0)
        return obs
    finally:
        c.close()


@scenario("udp_peers", "pymavlink", "who a UDP link answers: the first writer only, or every peer")
def udp_peers(v) -> dict:
    from pymavlink import mavutil

    port = v.raw_api_port
    a = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250, source_component=190)
    b = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=251, source_component=190)
    try:
        got = {"a": 0, "b": 0}
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            for name, conn in (("a", a), ("b", b)):
                conn.mav.heartbeat_send(6, 8, 0, 0, 0)
                while conn.recv_match(blocking=False) is not None:
                    got[name] += 1
            time.sleep(0.05)
        return {"second_peer_gets_telemetry": got["b"] > 0}
    finally:
        a.close()
        b.close()


MAVPROXY = str(Path(sys.executable).parent / "mavproxy.py")


@scenario("mavproxy", "MAVProxy", "MAVProxy on the GCS link: param fetch/set, mode change, arm, disarm")
def mavproxy(v) -> dict:
    obs: dict = {}
    _gcs_rates(v, 200000)  # MAVProxy (pure Python) cannot keep up with PX4 SITL's 50 Hz GCS streams at 4x
    try:
        with tempfile.TemporaryDirectory() as work:
            obs = _mavproxy(v, work)
    finally:
        _gcs_rates(v, 0)
    return obs


#: the streams PX4 SITL's startup script raises to 50 Hz on its GCS link (ATTITUDE_TARGET,
#: SERVO_OUTPUT_RAW: PX4 only; sim_bridge answers UNSUPPORTED, which changes nothing)
_GCS_FAST = (30, 31, 32, 33, 36, 83, 85)


def _gcs_rates(v, interval_us: int) -> None:
    """SET_MESSAGE_INTERVAL for the fast GCS streams (0 = back to the vehicle's default)."""
    c = Client(v, "gcs")
    try:
        c.wait_heartbeat()
        for msg_id in _GCS_FAST:
            c.command(511, msg_id, interval_us, timeout_s=2.0)
    finally:
        c.close()


def _mavproxy(v, work: str) -> dict:
    import threading

    obs: dict = {}
    proc = subprocess.Popen(
        [MAVPROXY, f"--master={v.url('gcs', 'mavproxy')}", "--cmd=set param_ftp false", "--nowait",
         f"--state-basedir={work}", f"--target-system={v.sysid}"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=work)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()

    mark = [0]

    def send(cmd: str) -> None:
        mark[0] = len(lines)
        proc.stdin.write(cmd + "\n")
        proc.stdin.flush()

    def until(pattern: str, timeout_s: float) -> str | None:
        """The first output line since the last command that matches."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for ln in list(lines)[mark[0]:]:
                if re.search(pattern, ln):
                    return ln
            time.sleep(0.05)
        return None

    try:
        obs["detected_vehicle"] = until(r"Detected vehicle", 20) is not None
        send("param fetch MIS_TAKEOFF_ALT")
        ln = until(r"MIS_TAKEOFF_ALT = [0-9.]+", 15)
        obs["param_fetch_shows"] = float(ln.split("=")[1]) if ln else None
        send("param set MIS_TAKEOFF_ALT 3.5")
        time.sleep(0.5)
        send("param fetch MIS_TAKEOFF_ALT")
        obs["param_set_read_back"] = until(r"MIS_TAKEOFF_ALT = 3\.5", 15) is not None
        send("param set MIS_TAKEOFF_ALT 2.5")
        send("long DO_SET_MODE 1 3 0")
        ln = until(r"DO_SET_MODE: \w+", 15)
        obs["long DO_SET_MODE 1 3 0 (Position)"] = ln.split(":")[-1].strip() if ln else None
        obs["mode_shown_after_position"] = bool(until(r"POSCTL", 15))
        send("long DO_SET_MODE 1 4 3")
        ln = until(r"DO_SET_MODE: \w+", 15)
        obs["long DO_SET_MODE 1 4 3 (Hold)"] = ln.split(":")[-1].strip() if ln else None
        send("arm throttle")
        obs["arm throttle"] = bool(until(r"(^|> )ARMED", 15))
        time.sleep(0.5)
        send("disarm")
        obs["disarm"] = bool(until(r"(^|> )DISARMED", 15))
        obs["fence_breach_warning"] = any("fence breach" in ln.lower() for ln in lines)
        v.log.append("mavproxy: " + " | ".join(ln.strip() for ln in lines[-40:]))
    finally:
        try:
            send("exit")
        except (BrokenPipeError, OSError):
            pass
        try:
            proc.wait(3)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return obs


@scenario("mavsdk", "MAVSDK-Python", "MAVSDK 4.x: health, takeoff altitude via params, params, offboard rules")
def mavsdk_session(v) -> dict:
    return asyncio.run(asyncio.wait_for(_mavsdk(v), 60))


async def _mavsdk(v) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    obs: dict = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(v.url("api", "mavsdk"))
        system = await sdk.first_autopilot(timeout_s=10.0)
        obs["autopilot_found"] = system is not None
        action, tel, param, off = ActionAsync(system), TelemetryAsync(system), ParamAsync(system), OffboardAsync(system)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not await tel.health_all_ok():
            await asyncio.sleep(0.1)
        obs["health_all_ok"] = await tel.health_all_ok()
        obs["takeoff_altitude_m"] = round(await action.get_takeoff_altitude(), 2)
        obs["get_param_int(COM_DISARM_PRFLT) error"] = None
        try:
            await param.get_param_int("COM_DISARM_PRFLT")
            obs["get_param_int(COM_DISARM_PRFLT) error"] = "none"
        except Exception as e:  # MAVSDK raises its ParamError on a type mismatch
            obs["get_param_int(COM_DISARM_PRFLT) error"] = type(e).__name__
        obs["get_param_int(NAV_DLL_ACT)"] = await param.get_param_int("NAV_DLL_ACT")
        obs["get_param_float(MIS_TAKEOFF_ALT)"] = round(await param.get_param_float("MIS_TAKEOFF_ALT"), 2)
        try:
            await off.start()
            obs["offboard.start() without setpoint"] = "started"
        except Exception as e:
            obs["offboard.start() without setpoint"] = type(e).__name__
        obs["in_air_on_ground"] = await tel.in_air()
        obs["flight_mode_at_rest"] = str(await tel.flight_mode()).split(".")[-1]
    return obs
