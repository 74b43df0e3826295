"""pymavlink-level conformance: messages, commands, parameter effects, missions and failsafes."""

from __future__ import annotations

import math
import time

import pytest
from sim_helpers import Gcs, free_port, nan7

from sim_bridge.vehicle import SimVehicle, VehicleConfig

pytestmark = pytest.mark.mavlink

HOLD, TAKEOFF, LAND, MISSION, RTL, OFFBOARD, POSITION = (50593792, 33816576, 100925440, 67371008, 84148224,
                                                         393216, 196608)
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3


def _fly_up(g, alt_m: float | None = None):
    g.wait_armable()
    if alt_m is not None:
        g.set_param("MIS_TAKEOFF_ALT", alt_m)
    assert g.command(400, 1) == ACCEPTED
    assert g.command(22, *nan7()) == ACCEPTED
    g.wait_mode(HOLD, 60)


def test_heartbeat_identity_and_all_streams(make_vehicle):
    v, g = make_vehicle(speedup=5)
    hb = g.wait_heartbeat()
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (2, 12, 1, 1)
    assert hb.base_mode & 1 and hb.custom_mode == HOLD and not hb.base_mode & 128
    wanted = {"SYS_STATUS", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION",
              "EXTENDED_SYS_STATE", "HOME_POSITION", "GPS_RAW_INT", "BATTERY_STATUS", "VFR_HUD", "SYSTEM_TIME",
              "MISSION_CURRENT", "POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_GLOBAL_INT"}
    seen = {}
    deadline = time.monotonic() + 10
    while wanted - set(seen) and time.monotonic() < deadline:
        m = g.recv()
        if m is not None:
            seen[m.get_type()] = m
    assert wanted <= set(seen), f"missing {wanted - set(seen)}"
    gp = seen["GLOBAL_POSITION_INT"]
    lat, lon, alt = v.config.world.geo.xy_to_wgs84(*v.config.world.centre_xy, v.config.world.ground_level_m)
    assert abs(gp.lat / 1e7 - lat) < 1e-6 and abs(gp.lon / 1e7 - lon) < 1e-6
    assert abs(gp.alt / 1000 - alt) < 0.05 and abs(gp.relative_alt) < 50
    assert seen["EXTENDED_SYS_STATE"].landed_state == 1
    st = g.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & 32)
    assert st.onboard_control_sensors_present & 0x100000 and st.onboard_control_sensors_health & 0x100000
    assert seen["BATTERY_STATUS"].battery_remaining == 100


def test_request_message_and_unsupported(make_vehicle):
    v, g = make_vehicle(speedup=5)
    got = _request(g, 148)  # the message comes before its ACK (as PX4)
    assert got[-1].result == ACCEPTED
    av = next(m for m in got if m.get_type() == "AUTOPILOT_VERSION")
    assert av.capabilities & 4 and av.capabilities & 8192
    got = _request(g, 242)
    assert got[-1].result == ACCEPTED and any(m.get_type() == "HOME_POSITION" for m in got)
    assert g.command(512, 9999) == DENIED
    assert g.command(183) == UNSUPPORTED  # DO_SET_SERVO: not implemented
    assert g.command(176, 1, 1, 0) == DENIED  # Manual mode: not flown by this vehicle


def _request(g, msg_id: int, timeout_s: float = 10.0) -> list:
    """MAV_CMD_REQUEST_MESSAGE; every message received up to and including its COMMAND_ACK, in order."""
    g.conn.mav.command_long_send(1, 1, 512, 0, msg_id, 0, 0, 0, 0, 0, 0)
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = g.recv()
        if m is not None:
            got.append(m)
            if m.get_type() == "COMMAND_ACK" and m.command == 512:
                return got
    raise AssertionError(f"no COMMAND_ACK for REQUEST_MESSAGE({msg_id}) within {timeout_s} s")


def test_requested_message_comes_before_its_ack(make_vehicle):
    """As PX4 SIH on the wire (docs/sim_bridge.md): the requested message first, then the COMMAND_ACK."""
    v, g = make_vehicle(speedup=5)
    for msg_id, kind in ((148, "AUTOPILOT_VERSION"), (242, "HOME_POSITION"), (49, "GPS_GLOBAL_ORIGIN")):
        g.drain()
        got = [m.get_type() for m in _request(g, msg_id)]
        assert got[-2:] == [kind, "COMMAND_ACK"], (kind, got[-4:])


def test_gps_global_origin_is_sent_once_unasked_with_the_time_it_was_set(world):
    """As PX4 SIH: GPS_GLOBAL_ORIGIN once on each link when the origin is set (boot), not streamed; its
    time_usec is the time it was set, on request too."""
    port = free_port()
    g = Gcs(port)  # listening before the vehicle boots, as PX4's API peer on 14540
    v = SimVehicle(VehicleConfig(world=world, speedup=10.0, api_port=port, gcs_port=None))
    try:
        v.start()
        origins, boot_ms = [], 0
        deadline = time.monotonic() + 30
        while boot_ms < 6000:  # 6 s of the vehicle's time
            assert time.monotonic() < deadline, f"only {boot_ms} ms of vehicle time in 30 s"
            m = g.recv()
            if m is None:
                continue
            boot_ms = getattr(m, "time_boot_ms", boot_ms)
            if m.get_type() == "GPS_GLOBAL_ORIGIN":
                origins.append((boot_ms, m))
        assert len(origins) == 1, [t for t, _ in origins]
        t_ms, first = origins[0]
        assert t_ms <= 1000 and first.time_usec <= 1_000_000
        lat, lon, alt = world.geo.xy_to_wgs84(*v.commander.origin.home_xyz)
        assert (first.latitude, first.longitude) == (round(lat * 1e7), round(lon * 1e7))
        asked = next(m for m in _request(g, 49) if m.get_type() == "GPS_GLOBAL_ORIGIN")
        assert asked.time_usec == first.time_usec and asked.latitude == first.latitude
    finally:
        v.stop()
        g.close()


def test_set_message_interval_changes_rate_in_sim_time(make_vehicle):
    v, g = make_vehicle(speedup=4)
    assert g.command(511, 30, 100000) == ACCEPTED  # ATTITUDE at 10 Hz
    assert g.command(511, 33, -1) == ACCEPTED  # GLOBAL_POSITION_INT off
    g.drain()
    g.wait("ATTITUDE")
    times, n_gpi = [], 0
    first = None
    while True:
        m = g.recv()
        if m is None:
            continue
        if m.get_type() == "ATTITUDE":
            times.append(m.time_boot_ms)
        if m.get_type() == "GLOBAL_POSITION_INT":
            n_gpi += 1
        first = first or times[0] if times else first
        if len(times) >= 21:
            break
    span_s = (times[-1] - times[0]) / 1000
    assert abs(span_s - 2.0) < 0.1, times
    assert n_gpi <= 1
    assert g.command(511, 33, 0) == ACCEPTED  # back to the default
    g.wait("GLOBAL_POSITION_INT", timeout_s=3)


def test_prearm_refuses_before_position_is_valid(world):
    from sim_bridge.commander import MAV_RESULT_TEMPORARILY_REJECTED, Commander
    from sim_bridge.params import ParamStore

    c = Commander(world, ParamStore(), 0.0, 0.0, 0.0)
    assert c.arm()[0] == MAV_RESULT_TEMPORARILY_REJECTED  # PX4's answer to a failed pre-arm check
    assert any("Preflight Fail" in t for _, t in c.events)
    c.step(2.0, 0.02)
    assert c.arm()[0] == 0 and c.armed


def test_offboard_loss_needs_sim_and_wall_time_without_setpoints(world):
    """At a speedup K the loss timeout in sim time is K times shorter in wall time; the failsafe also waits
    SIM_OF_LOSS_WALL of wall time, so a client stalled by its own CPU for a moment is not failed."""
    from sim_bridge.commander import Commander, Mode
    from sim_bridge.dynamics import Setpoint
    from sim_bridge.params import ParamStore

    wall = [100.0]
    params = ParamStore()
    c = Commander(world, params, 0.0, 0.0, 0.0, wall_clock=lambda: wall[0])
    now = 0.0
    for _ in range(150):  # 3 s sim of a 50 Hz stream, 30 ms wall apart (speedup ~0.7)
        now += 0.02
        wall[0] += 0.03
        c.offboard_input(Setpoint(0.0, 0.0, world.ground_level_m + 5.0))
        c.step(now, 0.02)
    assert c.arm()[0] == 0
    assert c.set_mode(Mode.OFFBOARD)[0] == 0 and c.mode == Mode.OFFBOARD
    # the stream stops: 2 s of sim pass in 0.2 s of wall (10x) -> no failsafe yet
    for _ in range(100):
        now += 0.02
        wall[0] += 0.002
        c.step(now, 0.02)
    assert c.mode == Mode.OFFBOARD
    wall[0] += params["SIM_OF_LOSS_WALL"]
    c.step(now + 0.02, 0.02)
    assert c.mode == Mode.HOLD and any("offboard signal lost" in t for _, t in c.events)


def test_offboard_entry_needs_one_setpoint_fresher_than_com_of_loss_t(world):
    """PX4's OffboardChecks: one setpoint younger than COM_OF_LOSS_T opens Offboard (MAVSDK's flow:
    one set_position_ned, then start()); one older than that (in sim and in wall time) does not.
    Disarmed, Offboard is taken as the user's choice and arming checks the signal (PX4 too)."""
    from sim_bridge.commander import MAV_RESULT_DENIED, MAV_RESULT_TEMPORARILY_REJECTED, Commander, Mode
    from sim_bridge.dynamics import Setpoint
    from sim_bridge.params import ParamStore

    wall = [100.0]
    params = ParamStore()
    c = Commander(world, params, 0.0, 0.0, 0.0, wall_clock=lambda: wall[0])
    c.step(2.0, 0.02)
    assert c.set_mode(Mode.OFFBOARD)[0] == 0 and c.mode == Mode.OFFBOARD
    assert c.arm()[0] == MAV_RESULT_TEMPORARILY_REJECTED  # never a setpoint
    assert c.set_mode(Mode.HOLD)[0] == 0 and c.arm()[0] == 0
    assert c.set_mode(Mode.OFFBOARD)[0] == MAV_RESULT_DENIED  # armed, never a setpoint
    assert any("Offboard denied" in t for _, t in c.events)
    c.offboard_input(Setpoint(0.0, 0.0, world.ground_level_m + 5.0))
    c.step(2.02, 0.02)
    wall[0] += 0.01
    assert c.set_mode(Mode.OFFBOARD)[0] == 0 and c.mode == Mode.OFFBOARD
    assert c.set_mode(Mode.HOLD)[0] == 0
    # the one setpoint ages past COM_OF_LOSS_T of sim time and SIM_OF_LOSS_WALL of wall time
    c.step(2.02 + params["COM_OF_LOSS_T"] + 0.02, 0.02)
    wall[0] += params["SIM_OF_LOSS_WALL"] + 0.01
    assert c.set_mode(Mode.OFFBOARD)[0] == MAV_RESULT_DENIED and c.mode == Mode.HOLD


def test_takeoff_nan_uses_mis_takeoff_alt_then_land_disarms(make_vehicle):
    v, g = make_vehicle(speedup=10)
    _fly_up(g, 7.0)
    m = g.wait("GLOBAL_POSITION_INT", lambda m: abs(m.relative_alt / 1000 - 7.0) < 0.3, 20)
    assert g.wait("EXTENDED_SYS_STATE").landed_state == 2
    assert g.command(400, 0) == DENIED  # not landed
    assert g.command(21) == ACCEPTED
    g.wait_mode(LAND)
    g.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 4, 10)
    g.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and not m.base_mode & 128, 60)
    assert abs(g.wait("GLOBAL_POSITION_INT").relative_alt) < 100
    assert m is not None


def test_reposition_frames_and_change_speed(make_vehicle):
    v, g = make_vehicle(speedup=10)
    _fly_up(g, 5.0)
    home = g.wait("HOME_POSITION")
    geo, cx, cy = v.config.world.geo, *v.config.world.centre_xy
    # frame 6: relative altitude
    lat, lon, _ = geo.xy_to_wgs84(cx + 20, cy, 0)
    assert g.command_int(192, 6, [-1, 1, 0, math.nan], int(lat * 1e7), int(lon * 1e7), 15.0) == ACCEPTED
    g.wait("GLOBAL_POSITION_INT", lambda m: abs(m.relative_alt / 1000 - 15) < 0.5
           and abs(m.lon / 1e7 - lon) < 2e-6, 40)
    # frame 0 (MAVSDK 4): AMSL altitude; change speed first, then check the ground speed never exceeds it
    assert g.command(178, 1, 2.0) == ACCEPTED
    lat, lon, alt = geo.xy_to_wgs84(cx - 20, cy + 10, home.altitude / 1000 + 10)
    assert g.command_int(192, 0, [-1, 1, 0, math.nan], int(lat * 1e7), int(lon * 1e7), alt) == ACCEPTED
    top = 0.0
    deadline = time.monotonic() + 40
    while time.monotonic() < deadline:
        m = g.wait("GLOBAL_POSITION_INT")
        top = max(top, math.hypot(m.vx, m.vy) / 100)
        if abs(m.lat / 1e7 - lat) < 2e-6 and abs(m.lon / 1e7 - lon) < 3e-6 and abs(m.alt / 1000 - alt) < 0.5:
            break
    else:
        raise AssertionError("goto frame 0 not reached")
    assert 1.5 < top <= 2.05
    # frame 5 (MAVSDK 3.x): AMSL too
    lat, lon, alt = geo.xy_to_wgs84(cx, cy, home.altitude / 1000 + 8)
    assert g.command_int(192, 5, [-1, 1, 0, math.nan], int(lat * 1e7), int(lon * 1e7), alt) == ACCEPTED
    g.wait("GLOBAL_POSITION_INT", lambda m: abs(m.alt / 1000 - alt) < 0.5 and abs(m.lon / 1e7 - lon) < 3e-6, 40)
    # outside the fence: denied
    lat, lon, _ = geo.xy_to_wgs84(cx + 1000, cy, 0)
    assert g.command_int(192, 6, [-1, 1, 0, math.nan], int(lat * 1e7), int(lon * 1e7), 10.0) == DENIED
    assert g.command_int(192, 10, [-1, 1, 0, math.nan], int(lat * 1e7), int(lon * 1e7), 10.0) == UNSUPPORTED


def test_params_list_read_set_and_validation(make_vehicle):
    v, g = make_vehicle(speedup=2)
    g.conn.mav.param_request_list_send(1, 1)
    got = {}
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        m = g.recv()
        if m is not None and m.get_type() == "PARAM_VALUE":
            got[m.param_id] = m
            if len(got) == m.param_count:
                break
    assert len(got) == len(v.params) and "MIS_TAKEOFF_ALT" in got
    assert got["NAV_DLL_ACT"].param_type == 6
    pv = g.set_param("MPC_XY_CRUISE", 3.5)
    assert abs(pv.param_value - 3.5) < 1e-6 and v.params["MPC_XY_CRUISE"] == pytest.approx(3.5)
    pv = g.set_param("NAV_DLL_ACT", 2, int_param=True)
    assert v.params["NAV_DLL_ACT"] == 2
    pv = g.set_param("MPC_XY_CRUISE", 500.0)  # out of range: refused, current value echoed
    assert abs(pv.param_value - 3.5) < 1e-6
    g.wait_text("MPC_XY_CRUISE")
    g.conn.mav.param_request_read_send(1, 1, b"RTL_RETURN_ALT", -1)
    assert g.wait("PARAM_VALUE", lambda m: m.param_id == "RTL_RETURN_ALT").param_value == 30.0  # PX4 default


def _upload(g, items, mission_type=0):
    g.conn.mav.mission_count_send(1, 1, len(items), mission_type)
    while True:
        m = g.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], timeout_s=5)
        if m.get_type() == "MISSION_ACK":
            return m.type
        g.conn.mav.mission_item_int_send(1, 1, m.seq, *items[m.seq], mission_type)


def _wp(geo, x, y, rel_alt, cmd=16, hold_s=0.0):
    lat, lon, _ = geo.xy_to_wgs84(x, y, 0)
    return (6, cmd, 0, 1, hold_s, 0.0, 0.0, math.nan, int(lat * 1e7), int(lon * 1e7), rel_alt)


def test_mission_upload_download_clear_and_fly(make_vehicle):
    v, g = make_vehicle(speedup=20)
    geo, (cx, cy) = v.config.world.geo, v.config.world.centre_xy
    items = [_wp(geo, cx, cy, 6, cmd=22), _wp(geo, cx + 15, cy, 8), (2, 178, 0, 1, 1, 3.0, -1, 0, 0, 0, 0),
             _wp(geo, cx + 15, cy + 15, 8, hold_s=1.0), _wp(geo, cx, cy + 15, 8, cmd=21)]
    # disarmed, PX4 takes Mission without a mission as the user's choice; arming then refuses
    assert g.set_mode(4, 4) == ACCEPTED
    assert g.command(400, 1) == TEMPORARILY_REJECTED
    assert g.set_mode(4, 3) == ACCEPTED
    assert _upload(g, items) == 0
    # download
    g.conn.mav.mission_request_list_send(1, 1, 0)
    count = g.wait("MISSION_COUNT").count
    assert count == len(items)
    for seq in range(count):
        g.conn.mav.mission_request_int_send(1, 1, seq, 0)
        it = g.wait("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s)
        assert it.command == items[seq][1] and it.x == items[seq][8]
    g.conn.mav.mission_ack_send(1, 1, 0, 0)
    # fence and rally read back empty; unsupported item is refused
    g.conn.mav.mission_request_list_send(1, 1, 1)
    assert g.wait("MISSION_COUNT", lambda m: m.mission_type == 1).count == 0
    bad = [(6, 205, 0, 1, 0, 0, 0, 0, 0, 0, 0)]
    assert _upload(g, bad) == 3
    # fly
    g.wait_armable()
    assert g.command(400, 1) == ACCEPTED
    assert g.command(300, 0, 0) == ACCEPTED
    g.wait_mode(MISSION)
    reached, currents = [], set()
    deadline = time.monotonic() + 60
    while len(reached) < len(items) and time.monotonic() < deadline:
        m = g.recv()
        if m is None:
            continue
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        elif m.get_type() == "MISSION_CURRENT":
            currents.add(m.seq)
    assert reached == list(range(len(items)))
    assert {0, 1, 3, 4} <= currents
    g.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and not m.base_mode & 128, 30)
    s = v.commander.state
    assert math.hypot(s.x_m - cx, s.y_m - cy - 15) < 3.0 and s.on_ground
    assert g.wait("MISSION_CURRENT").mission_state == 5
    # clear
    g.conn.mav.mission_clear_all_send(1, 1, 0)
    assert g.wait("MISSION_ACK").type == 0 and not v.commander.mission.items


def _stream_offboard(g, v, duration_wall_s, north_m, east_m, down_m, rate_hz=20.0):
    """Send position setpoints at rate_hz (wall) for a while; returns the messages received meanwhile."""
    seen = []
    end = time.monotonic() + duration_wall_s
    while time.monotonic() < end:
        g.conn.mav.set_position_target_local_ned_send(0, 1, 1, 1, 2552, north_m, east_m, down_m, 0, 0, 0, 0, 0, 0,
                                                      0.0, 0.0)
        nxt = time.monotonic() + 1.0 / rate_hz
        while time.monotonic() < nxt:
            m = g.recv(max(nxt - time.monotonic(), 0.001))
            if m is not None:
                seen.append(m)
    return seen


def test_offboard_stream_rule_setpoints_and_loss_failsafe(make_vehicle):
    v, g = make_vehicle(speedup=2, params={"COM_OBL_RC_ACT": 4})
    _fly_up(g, 5.0)
    assert g.set_mode(6, 0) == DENIED  # no setpoint stream yet
    lp = g.wait("LOCAL_POSITION_NED")
    _stream_offboard(g, v, 0.8, lp.x + 10, lp.y, -8.0)  # 1.6 s sim of 10 Hz-in-sim setpoints
    assert g.set_mode(6, 0) == ACCEPTED
    g.wait_mode(OFFBOARD)
    _stream_offboard(g, v, 6.0, lp.x + 10, lp.y, -8.0)
    m = g.wait("LOCAL_POSITION_NED")
    assert abs(m.x - lp.x - 10) < 0.5 and abs(m.z + 8.0) < 0.5
    pt = g.wait("POSITION_TARGET_LOCAL_NED")
    assert abs(pt.x - lp.x - 10) < 0.1
    # stop streaming: after COM_OF_LOSS_T the failsafe lands (COM_OBL_RC_ACT = 4)
    g.wait_text("offboard signal lost", 10)
    assert g.wait_mode(LAND, 5).system_status == 5  # MAV_STATE_CRITICAL while the failsafe acts


def test_datalink_loss_failsafe_returns(make_vehicle, world):
    v, g = make_vehicle(speedup=20, params={"NAV_DLL_ACT": 2, "COM_DL_LOSS_T": 5.0, "RTL_RETURN_ALT": 10.0})
    _fly_up(g, 5.0)
    while v.commander._gcs_last is None:
        g.recv()
    g.heartbeat = False
    g.wait_text("data link lost", 20)
    g.wait_mode(RTL, 5)
    g.heartbeat = True
    g.wait_text("regained", 10)


def test_geofence_breach_holds(make_vehicle):
    v, g = make_vehicle(speedup=2, params={"GF_MAX_VER_DIST": 10.0, "GF_ACTION": 2})
    _fly_up(g, 5.0)
    home = g.wait("HOME_POSITION")
    geo, (cx, cy) = v.config.world.geo, v.config.world.centre_xy
    lat, lon, _ = geo.xy_to_wgs84(cx, cy, 0)
    # GF_MAX_VER_DIST makes a 15 m target illegal: goto refused
    assert g.command_int(192, 6, [-1, 1, 0, math.nan], int(lat * 1e7), int(lon * 1e7), 15.0) == DENIED
    # offboard climb through the ceiling: breach -> Hold, announced; SYS_STATUS geofence bit drops
    lp = g.wait("LOCAL_POSITION_NED")
    _stream_offboard(g, v, 0.8, lp.x, lp.y, -20.0)
    assert g.set_mode(6, 0) == ACCEPTED
    seen = []
    end = time.monotonic() + 10
    while time.monotonic() < end and not any(m.get_type() == "STATUSTEXT" and "geofence" in m.text.lower()
                                             for m in seen):
        seen += _stream_offboard(g, v, 0.1, lp.x, lp.y, -20.0)
    assert v.commander.fence_breached
    g.wait_mode(HOLD, 5)
    assert -g.wait("LOCAL_POSITION_NED").z < 12.0
    g.wait("SYS_STATUS", lambda m: not m.onboard_control_sensors_health & 0x100000, 5)
    assert home is not None


def test_low_battery_warns_then_returns(make_vehicle):
    v, g = make_vehicle(speedup=20, params={"SIM_BAT_START": 0.16, "SIM_BAT_FLIGHT_S": 60.0, "RTL_RETURN_ALT": 8.0})
    _fly_up(g, 5.0)
    g.wait_text("low battery", 20)
    g.wait_text("battery critical", 20)
    g.wait_mode(RTL, 5)
    assert g.wait("BATTERY_STATUS").charge_state >= 3


def test_rtl_returns_home_and_lands(make_vehicle):
    v, g = make_vehicle(speedup=20, params={"RTL_RETURN_ALT": 12.0, "RTL_DESCEND_ALT": 6.0})
    _fly_up(g, 5.0)
    geo, (cx, cy) = v.config.world.geo, v.config.world.centre_xy
    lat, lon, _ = geo.xy_to_wgs84(cx + 25, cy - 10, 0)
    assert g.command_int(192, 6, [-1, 1, 0, math.nan], int(lat * 1e7), int(lon * 1e7), 5.0) == ACCEPTED
    g.wait("GLOBAL_POSITION_INT", lambda m: abs(m.lon / 1e7 - lon) < 3e-6 and abs(m.lat / 1e7 - lat) < 3e-6, 40)
    assert g.command(20) == ACCEPTED
    g.wait_mode(RTL)
    top = g.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 11500, 30)
    g.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and not m.base_mode & 128, 90)
    s = v.commander.state
    assert math.hypot(s.x_m - cx, s.y_m - cy) < 2.5 and top is not None


def test_position_mode_manual_control(make_vehicle):
    v, g = make_vehicle(speedup=5)
    _fly_up(g, 5.0)
    assert g.set_mode(3, 0) == ACCEPTED
    g.wait_mode(POSITION)
    x0 = v.commander.state.x_m
    end = time.monotonic() + 2.0
    while time.monotonic() < end:  # full forward stick, yaw 0 = east
        g.conn.mav.manual_control_send(1, 1000, 0, 500, 0, 0)
        g.recv(0.02)
    assert v.commander.state.x_m - x0 > 5.0


def test_tcp_and_several_clients(make_vehicle):
    from pymavlink import mavutil

    v, g = make_vehicle(speedup=5, tcp=True)
    host, port = v.endpoints["tcp"]
    t = mavutil.mavlink_connection(f"tcp:{host}:{port}", source_system=254)
    try:
        hb = t.wait_heartbeat(timeout=5)
        assert hb is not None and hb.autopilot == 12
        t.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
        assert t.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=5) is not None
        # the UDP client keeps getting telemetry meanwhile
        g.wait("GLOBAL_POSITION_INT")
    finally:
        t.close()


def test_offboard_global_int_and_velocity_setpoints(make_vehicle):
    v, g = make_vehicle(speedup=2)
    _fly_up(g, 5.0)
    geo, (cx, cy) = v.config.world.geo, v.config.world.centre_xy
    lat, lon, _ = geo.xy_to_wgs84(cx - 6, cy + 4, 0)

    def global_sp(duration_s):
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            g.conn.mav.set_position_target_global_int_send(0, 1, 1, 6, 0b110111111000, int(lat * 1e7),
                                                           int(lon * 1e7), 7.0, 0, 0, 0, 0, 0, 0, 0, 0)
            g.recv(0.05)

    global_sp(0.8)
    assert g.set_mode(6, 0) == ACCEPTED
    global_sp(5.0)
    s = v.commander.state
    assert math.hypot(s.x_m - cx + 6, s.y_m - cy - 4) < 0.5 and abs(s.z_m - v.commander.home_xyz[2] - 7) < 0.5
    # velocity only (type_mask ignores position, accel, yaw): 1 m/s north, yaw rate held at 0
    y0 = v.commander.state.y_m
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        g.conn.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0b010111000111, 0, 0, 0, 1.0, 0, 0, 0, 0, 0,
                                                      0, 0)
        g.recv(0.05)
    gp = g.wait("GLOBAL_POSITION_INT")
    assert abs(gp.vx / 100 - 1.0) < 0.15 and abs(gp.vy) < 15
    assert v.commander.state.y_m - y0 > 2.5
    att = g.wait("ATTITUDE")
    assert abs(att.yaw - math.pi / 2) < 0.05  # start yaw 0 (east) is NED heading 90 deg


def test_custom_modes_match_px4_numbers():
    from sim_bridge.commander import Mode

    assert {m.name: m.custom_mode for m in Mode} == {
        "POSITION": POSITION, "HOLD": HOLD, "TAKEOFF": TAKEOFF, "MISSION": MISSION, "RTL": RTL, "LAND": LAND,
        "OFFBOARD": OFFBOARD}
    assert all(Mode.from_custom_mode(m.custom_mode) is m for m in Mode)


def test_mission_set_current_skips_items(make_vehicle):
    v, g = make_vehicle(speedup=20)
    geo, (cx, cy) = v.config.world.geo, v.config.world.centre_xy
    items = [_wp(geo, cx + 30, cy, 6), _wp(geo, cx + 30, cy + 30, 6), _wp(geo, cx + 5, cy + 5, 6)]
    assert _upload(g, items) == 0
    assert g.command(224, 2) == ACCEPTED
    assert g.wait("MISSION_CURRENT", lambda m: m.seq == 2).total == 3
    assert g.command(224, 7) == DENIED
    g.wait_armable()
    assert g.command(400, 1) == ACCEPTED and g.command(300) == ACCEPTED
    first = g.wait("MISSION_ITEM_REACHED", timeout_s=30)
    assert first.seq == 2
    s = v.commander.state
    assert math.hypot(s.x_m - cx - 5, s.y_m - cy - 5) < 2.5
    # MISSION_SET_CURRENT (the message) works as well
    g.conn.mav.mission_set_current_send(1, 1, 0)
    g.wait("MISSION_CURRENT", lambda m: m.seq == 0)


def test_speedup_announced_as_read_only_sim_speedup(make_vehicle):
    """The vehicle announces its speedup as SIM_SPEEDUP (PARAM_REQUEST_READ); a PARAM_SET cannot change it."""
    from sim_bridge.params import ParamError, ParamStore

    v, g = make_vehicle(speedup=7.5)
    g.conn.mav.param_request_read_send(1, 1, b"SIM_SPEEDUP", -1)
    assert g.wait("PARAM_VALUE", lambda m: m.param_id == "SIM_SPEEDUP").param_value == pytest.approx(7.5)
    pv = g.set_param("SIM_SPEEDUP", 2.0)
    assert pv.param_value == pytest.approx(7.5) and v.params["SIM_SPEEDUP"] == 7.5
    g.wait_text("read-only")
    with pytest.raises(ParamError, match="read-only"):
        ParamStore({"SIM_SPEEDUP": 3.0})  # `--param SIM_SPEEDUP=3` is refused at boot: --speedup sets it


def test_agent_link_adopts_the_announced_speedup(make_vehicle):
    from hett_uav.onboard.link import MavlinkVehicle

    v, _ = make_vehicle(speedup=6.0, gcs=False)
    link = MavlinkVehicle(f"udpin:127.0.0.1:{v.config.api_port}", speedup=1.0)
    try:
        link.wait_ready(10.0)
        assert link.adopt_announced_speedup() == pytest.approx(6.0) and link.speedup == pytest.approx(6.0)
    finally:
        link.close()
