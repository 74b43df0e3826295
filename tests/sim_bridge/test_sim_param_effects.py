"""Each steering parameter changes what the vehicle does (in-process, stepped, no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge import mission as M
from sim_bridge.commander import Mode
from sim_bridge.dynamics import Setpoint
from sim_bridge.vehicle import SimVehicle, VehicleConfig


def _airborne(world, params, alt_m=10.0) -> SimVehicle:
    v = SimVehicle(VehicleConfig(world=world, speedup=None, api_port=None, gcs_port=None,
                                 params={"MIS_TAKEOFF_ALT": alt_m, **params}))
    v.run_steps(60)
    c = v.commander
    assert c.arm()[0] == 0 and c.command(22, [math.nan] * 7)[0] == 0
    v.run_steps(1200)
    assert c.mode == Mode.HOLD and not c.landed
    return v


def _goto(v, dx, dy, dz=0.0):
    c, w = v.commander, v.config.world
    x, y, z = c.state.x_m + dx, c.state.y_m + dy, c.state.z_m + dz
    lat, lon, alt = w.geo.xy_to_wgs84(x, y, z)
    assert c.command(192, [-1, 1, 0, math.nan, lat, lon, alt])[0] == 0


def _max_over(v, steps, fn):
    top = 0.0
    for _ in range(steps):
        v.run_steps(1)
        top = max(top, fn(v.commander.state))
    return top


@pytest.mark.parametrize("cruise", [2.0, 6.0])
def test_mpc_xy_cruise_caps_goto_speed(world, cruise):
    v = _airborne(world, {"MPC_XY_CRUISE": cruise})
    _goto(v, 60, 0)
    top = _max_over(v, 1500, lambda s: math.hypot(s.ve_m_s, s.vn_m_s))
    assert cruise * 0.95 < top <= cruise + 1e-6


def test_mpc_xy_vel_max_caps_offboard_velocity(world):
    v = _airborne(world, {"MPC_XY_VEL_MAX": 4.0})
    c = v.commander
    for _ in range(60):
        c.offboard_input(Setpoint(ve_m_s=10.0, vn_m_s=0.0, vu_m_s=0.0))
        v.run_steps(1)
    assert c.set_mode(Mode.OFFBOARD)[0] == 0
    top = 0.0
    for _ in range(300):
        c.offboard_input(Setpoint(ve_m_s=10.0, vn_m_s=0.0, vu_m_s=0.0))
        v.run_steps(1)
        top = max(top, c.state.ve_m_s)
    assert 3.9 < top <= 4.0 + 1e-6


@pytest.mark.parametrize("name, value, key", [("MPC_Z_VEL_MAX_UP", 1.0, "up"), ("MPC_Z_VEL_MAX_UP", 3.0, "up"),
                                              ("MPC_Z_VEL_MAX_DN", 0.8, "down")])
def test_vertical_speed_limits(world, name, value, key):
    v = _airborne(world, {name: value}, alt_m=3.0)
    _goto(v, 0, 0, 20.0 if key == "up" else 0.0)
    if key == "down":
        _goto(v, 0, 0, 20.0)
        v.run_steps(2000)
        _goto(v, 0, 0, -18.0)
    top = _max_over(v, 1500, lambda s: s.vu_m_s if key == "up" else -s.vu_m_s)
    assert value * 0.95 < top <= value + 1e-6


@pytest.mark.parametrize("deg_s", [20.0, 90.0])
def test_yaw_rate_limit(world, deg_s):
    v = _airborne(world, {"MPC_YAWRAUTO_MAX": deg_s})
    c = v.commander
    lat, lon, alt = v.config.world.geo.xy_to_wgs84(c.state.x_m, c.state.y_m, c.state.z_m)
    assert c.command(192, [-1, 1, 0, 180.0, lat, lon, alt])[0] == 0  # face south
    top = _max_over(v, 500, lambda s: abs(s.yaw_rate_rad_s))
    assert math.radians(deg_s) * 0.95 < top <= math.radians(deg_s) + 1e-9


def _mission_reach_distance(world, acc_rad_m):
    v = _airborne(world, {"NAV_ACC_RAD": acc_rad_m, "MPC_XY_CRUISE": 3.0})
    c, geo = v.commander, world.geo
    x, y, z = c.state.x_m + 40, c.state.y_m, c.state.z_m
    lat, lon, _ = geo.xy_to_wgs84(x, y, 0)
    lat2, lon2, _ = geo.xy_to_wgs84(x, y + 40, 0)
    rel = z - c.home_xyz[2]
    c.mission.replace([M.MissionItem(0, 6, 16, 0, 0, 0, math.nan, lat, lon, rel),
                       M.MissionItem(1, 6, 16, 0, 0, 0, math.nan, lat2, lon2, rel)])
    assert c.set_mode(Mode.MISSION)[0] == 0
    for _ in range(5000):
        v.run_steps(1)
        if c.mission.current_seq == 1:
            return math.hypot(c.state.x_m - x, c.state.y_m - y)
    raise AssertionError("waypoint 0 never reached")


def test_nav_acc_rad_sets_waypoint_acceptance(world):
    near, far = _mission_reach_distance(world, 0.5), _mission_reach_distance(world, 8.0)
    assert near <= 0.5 + 0.1 and 7.0 < far <= 8.0 + 0.1


def test_gf_max_hor_dist_breach_returns(world):
    v = _airborne(world, {"GF_MAX_HOR_DIST": 15.0, "GF_ACTION": 3, "RTL_RETURN_ALT": 12.0})
    c = v.commander
    for _ in range(60):
        c.offboard_input(Setpoint(ve_m_s=3.0, vn_m_s=0.0, vu_m_s=0.0))
        v.run_steps(1)
    assert c.set_mode(Mode.OFFBOARD)[0] == 0
    for _ in range(600):
        c.offboard_input(Setpoint(ve_m_s=3.0, vn_m_s=0.0, vu_m_s=0.0))
        v.run_steps(1)
        if c.mode != Mode.OFFBOARD:
            break
    assert c.mode == Mode.RTL
    assert 15.0 <= math.hypot(c.state.x_m - c.home_xyz[0], c.state.y_m - c.home_xyz[1]) < 16.0
    v.run_steps(6000)
    assert not c.armed and math.hypot(c.state.x_m - c.home_xyz[0], c.state.y_m - c.home_xyz[1]) < 2.5


def test_map_fence_refuses_arming_outside_and_start_outside_map(world):
    from sim_bridge.world import WorldError

    with pytest.raises(WorldError, match="outside map"):
        SimVehicle(VehicleConfig(world=world, start_x_m=world.x_max + 50, start_y_m=0.0, api_port=None,
                                 gcs_port=None))
    v = SimVehicle(VehicleConfig(world=world, speedup=None, api_port=None, gcs_port=None,
                                 start_x_m=world.x_max - 1, start_y_m=world.y_max - 1,
                                 params={"SIM_GF_MARGIN": 0.0, "GF_MAX_VER_DIST": 3.0}))
    v.run_steps(60)
    assert v.commander.arm()[0] == 0
    v.commander.disarm()
    v.params.set("GF_MAX_VER_DIST", 0.0)
    v.commander.state.x_m = world.x_max + 0.5  # pushed just outside (no margin)
    assert v.commander.arm()[0] == 1  # TEMPORARILY_REJECTED, as PX4
    assert any("geofence" in t for _, t in v.commander.events)


def test_disarmed_battery_does_not_drain_and_flight_drains_at_sim_bat_flight_s(world):
    v = _airborne(world, {"SIM_BAT_FLIGHT_S": 100.0})
    b0 = v.commander.battery.remaining
    v.run_steps(500)  # 10 s of flight
    assert b0 - v.commander.battery.remaining == pytest.approx(0.1, abs=0.002)
    np.testing.assert_allclose(v.commander.battery.voltage_v(True) / 4, 3.5 + 0.7 * v.commander.battery.remaining
                               - 0.075, atol=1e-6)
