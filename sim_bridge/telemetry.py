"""Telemetry: PX4-like message builders and per-link stream tables (rates in sim time).

Each link keeps its own table, as each PX4 MAVLink instance does: SET_MESSAGE_INTERVAL received on a
link changes that link only. Rates above the vehicle's step rate are delivered once per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hett_uav.citynav.geo import yaw_to_heading
from sim_bridge.commander import Commander, Mode
from sim_bridge.dynamics import attitude_from_accel

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12

HEARTBEAT, SYS_STATUS, SYSTEM_TIME, GPS_RAW_INT = 0, 1, 2, 24
ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 30, 31, 32, 33
MISSION_CURRENT, VFR_HUD, POSITION_TARGET_LOCAL_NED, POSITION_TARGET_GLOBAL_INT = 42, 74, 85, 87
BATTERY_STATUS, AUTOPILOT_VERSION, HOME_POSITION, EXTENDED_SYS_STATE = 147, 148, 242, 245
GPS_GLOBAL_ORIGIN = 49

#: Default rates (Hz) per link profile, close to PX4's "onboard" and "normal" (GCS) MAVLink modes.
DEFAULT_RATES_HZ: dict[str, dict[int, float]] = {
    "onboard": {HEARTBEAT: 1, SYS_STATUS: 5, EXTENDED_SYS_STATE: 5, GLOBAL_POSITION_INT: 50,
                LOCAL_POSITION_NED: 30, ATTITUDE: 20, ATTITUDE_QUATERNION: 20, GPS_RAW_INT: 5,
                BATTERY_STATUS: 1, VFR_HUD: 10, SYSTEM_TIME: 1, HOME_POSITION: 0.5, MISSION_CURRENT: 1,
                POSITION_TARGET_LOCAL_NED: 10, POSITION_TARGET_GLOBAL_INT: 10},
    "gcs": {HEARTBEAT: 1, SYS_STATUS: 1, EXTENDED_SYS_STATE: 1, GLOBAL_POSITION_INT: 5,
            LOCAL_POSITION_NED: 1, ATTITUDE: 20, ATTITUDE_QUATERNION: 10, GPS_RAW_INT: 1,
            BATTERY_STATUS: 0.5, VFR_HUD: 4, SYSTEM_TIME: 1, HOME_POSITION: 0.5, MISSION_CURRENT: 1,
            POSITION_TARGET_LOCAL_NED: 1.5, POSITION_TARGET_GLOBAL_INT: 1.5},
}
#: GPS_GLOBAL_ORIGIN is not streamed: as PX4, each link gets it once unasked (the origin is set at boot), and on
#: request; its time_usec is when the origin was set, not when it is sent.
STREAMABLE = set(DEFAULT_RATES_HZ["onboard"]) | {AUTOPILOT_VERSION, GPS_GLOBAL_ORIGIN}

SENSOR_GYRO, SENSOR_ACCEL, SENSOR_MAG, SENSOR_BARO, SENSOR_GPS = 1, 2, 4, 8, 32
SENSOR_MOTORS, SENSOR_GEOFENCE, SENSOR_AHRS = 0x8000, 0x100000, 0x200000
SENSOR_BATTERY, SENSOR_PREARM = 0x2000000, 0x10000000
CAPABILITIES = 4 | 8 | 16 | 128 | 256 | 8192  # MISSION_INT, COMMAND_INT, bytewise, SET_POS_TGT local/global, MAVLink 2
PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255


class StreamTable:
    """Which messages a link streams, and when each is next due (sim seconds)."""

    def __init__(self, profile: str):
        if profile not in DEFAULT_RATES_HZ:
            raise ValueError(f"unknown stream profile {profile!r}")
        self.profile = profile
        self.interval_s: dict[int, float | None] = {k: 1.0 / v for k, v in DEFAULT_RATES_HZ[profile].items()}
        self.next_due_s: dict[int, float] = {k: 0.0 for k in self.interval_s}

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, >0 interval in microseconds."""
        if msg_id not in STREAMABLE or msg_id == AUTOPILOT_VERSION:
            return False
        if interval_us < 0:
            self.interval_s[msg_id] = None
        elif interval_us == 0:
            rate = DEFAULT_RATES_HZ[self.profile].get(msg_id)
            self.interval_s[msg_id] = 1.0 / rate if rate else None
        else:
            self.interval_s[msg_id] = interval_us / 1e6
        self.next_due_s[msg_id] = now_s
        return True

    def due(self, now_s: float, eps_s: float) -> list[int]:
        out = []
        for msg_id, interval in self.interval_s.items():
            if interval is None:
                continue
            due = self.next_due_s.get(msg_id, 0.0)
            if now_s + eps_s >= due:
                out.append(msg_id)
                nxt = due + interval
                self.next_due_s[msg_id] = nxt if nxt > now_s - interval else now_s + interval
        return out


@dataclass
class Snapshot:
    """The estimated state in MAVLink's frames, computed once per step."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    north_m: float
    east_m: float
    down_m: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float
    heading_rad: float
    roll_rad: float
    pitch_rad: float
    yaw_rate_ned_rad_s: float


def snapshot(cmd: Commander) -> Snapshot:
    s = cmd.state
    ex, ey, ez = cmd.estimated_xyz()
    lat, lon, alt = cmd.world.geo.xy_to_wgs84(ex, ey, ez)
    north, east, down = cmd.origin.ned.wgs84_to_ned(lat, lon, alt)
    heading = yaw_to_heading(s.yaw_rad)
    roll, pitch = attitude_from_accel(s.ae_m_s2, s.an_m_s2, heading)
    return Snapshot(lat, lon, alt, alt - cmd.home_amsl_m(), north, east, down, s.vn_m_s, s.ve_m_s, -s.vu_m_s,
                    heading, roll, pitch, -s.yaw_rate_rad_s)


def _euler_to_quat(roll: float, pitch: float, yaw: float) -> list[float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def landed_state(cmd: Commander) -> int:
    if cmd.landed:
        return 1
    if cmd.unit.taking_off(cmd):
        return 3
    if cmd.landing:
        return 4
    return 2


def mission_state(cmd: Commander) -> int:
    """MISSION_STATE: 1 no mission, 2 not started, 3 active, 4 paused, 5 complete."""
    if not cmd.mission.items:
        return 1
    if cmd.mission_complete:
        return 5
    if cmd.mode == Mode.MISSION:
        return 3
    return 4 if cmd.mission.current_seq > 0 else 2


def build(msg_id: int, mav, cmd: Commander, snap: Snapshot, clock):
    """Build one telemetry message for a link's encoder `mav`; None if the id is not a stream."""
    s = cmd.state
    if msg_id == HEARTBEAT:
        base = 1 | 16 | cmd.unit.base_mode_flags
        if cmd.armed:
            base |= 128
        status = (5 if cmd.failsafe_active else 4) if cmd.armed else 3  # MAV_STATE CRITICAL / ACTIVE / STANDBY
        return mav.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base, cmd.mode.custom_mode, status)
    if msg_id == SYS_STATUS:
        sensors = SENSOR_GYRO | SENSOR_ACCEL | SENSOR_MAG | SENSOR_BARO | SENSOR_GPS | SENSOR_MOTORS | \
            SENSOR_GEOFENCE | SENSOR_AHRS | SENSOR_BATTERY | SENSOR_PREARM
        health = sensors & ~(SENSOR_GPS | SENSOR_GEOFENCE | SENSOR_PREARM | SENSOR_BATTERY)
        if cmd.gps_valid:
            health |= SENSOR_GPS
        if not cmd.fence_breached:
            health |= SENSOR_GEOFENCE
        if cmd.armed or cmd.prearm_problem() is None:
            health |= SENSOR_PREARM
        if cmd.battery.remaining > cmd.params["BAT_CRIT_THR"]:
            health |= SENSOR_BATTERY
        b = cmd.battery
        return mav.sys_status_encode(sensors, sensors, health, 150, int(b.voltage_v(cmd.armed) * 1000),
                                     int(b.current_a(cmd.armed) * 100), int(round(b.remaining * 100)),
                                     min(cmd.comm_drop_rate_cpct, 10000), cmd.comm_errors, 0, 0, 0, 0)
    if msg_id == SYSTEM_TIME:
        return mav.system_time_encode(clock.unix_usec, clock.time_boot_ms)
    if msg_id == GPS_RAW_INT:
        fix = 3 if cmd.gps_valid else 0
        vel = math.hypot(s.vn_m_s, s.ve_m_s)
        cog = int(math.degrees(math.atan2(s.ve_m_s, s.vn_m_s)) % 360 * 100) if vel > 0.2 else 65535
        return mav.gps_raw_int_encode(clock.time_usec, fix, int(round(snap.lat_deg * 1e7)),
                                      int(round(snap.lon_deg * 1e7)), int(snap.alt_amsl_m * 1000), 80, 120,
                                      int(vel * 100), cog, 12 if fix else 0,
                                      int(snap.alt_amsl_m * 1000), 500, 800, 100, 0, 0)
    if msg_id == ATTITUDE:
        return mav.attitude_encode(clock.time_boot_ms, snap.roll_rad, snap.pitch_rad, snap.heading_rad, 0.0, 0.0,
                                   snap.yaw_rate_ned_rad_s)
    if msg_id == ATTITUDE_QUATERNION:
        q = _euler_to_quat(snap.roll_rad, snap.pitch_rad, snap.heading_rad)
        return mav.attitude_quaternion_encode(clock.time_boot_ms, q[0], q[1], q[2], q[3], 0.0, 0.0,
                                              snap.yaw_rate_ned_rad_s)
    if msg_id == LOCAL_POSITION_NED:
        return mav.local_position_ned_encode(clock.time_boot_ms, snap.north_m, snap.east_m, snap.down_m,
                                             snap.vn_m_s, snap.ve_m_s, snap.vd_m_s)
    if msg_id == GLOBAL_POSITION_INT:
        hdg = int(round(math.degrees(snap.heading_rad) % 360 * 100)) % 36000
        return mav.global_position_int_encode(clock.time_boot_ms, int(round(snap.lat_deg * 1e7)),
                                              int(round(snap.lon_deg * 1e7)), int(round(snap.alt_amsl_m * 1000)),
                                              int(round(snap.rel_alt_m * 1000)), int(round(snap.vn_m_s * 100)),
                                              int(round(snap.ve_m_s * 100)), int(round(snap.vd_m_s * 100)), hdg)
    if msg_id == MISSION_CURRENT:
        n = len(cmd.mission.items)
        seq = min(cmd.mission.current_seq, max(n - 1, 0))
        return mav.mission_current_encode(seq, n, mission_state(cmd), 1 if cmd.mode == Mode.MISSION else 0)
    if msg_id == VFR_HUD:
        gs = math.hypot(s.vn_m_s, s.ve_m_s)
        hdg = int(round(math.degrees(snap.heading_rad))) % 360
        throttle = 0 if not cmd.armed else 50 if not cmd.landed else 10
        return mav.vfr_hud_encode(gs, gs, hdg, throttle, snap.alt_amsl_m, -snap.vd_m_s)
    if msg_id in (POSITION_TARGET_LOCAL_NED, POSITION_TARGET_GLOBAL_INT):
        return _position_target(msg_id, mav, cmd, clock)
    if msg_id == BATTERY_STATUS:
        b = cmd.battery
        cell_mv = int(b.voltage_v(cmd.armed) / b.cells * 1000)
        volts = [cell_mv] * b.cells + [65535] * (10 - b.cells)
        p = cmd.params
        charge = 4 if b.remaining <= p["BAT_EMERGEN_THR"] else 3 if b.remaining <= p["BAT_CRIT_THR"] else \
            2 if b.remaining <= p["BAT_LOW_THR"] else 1
        t_left = int(b.remaining * p["SIM_BAT_FLIGHT_S"])
        return mav.battery_status_encode(0, 0, 1, 32767, volts, int(b.current_a(cmd.armed) * 100),
                                         int(b.consumed_mah()), -1, int(round(b.remaining * 100)), t_left, charge)
    if msg_id == HOME_POSITION:
        hx, hy, hz = cmd.home_xyz
        lat, lon, alt = cmd.world.geo.xy_to_wgs84(hx, hy, hz)
        n, e, d = cmd.origin.ned.wgs84_to_ned(lat, lon, alt)
        return mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                        n, e, d, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, clock.time_usec)
    if msg_id == GPS_GLOBAL_ORIGIN:  # LOCAL_NED's origin: where the estimator started, for the whole run
        lat, lon, alt = cmd.world.geo.xy_to_wgs84(*cmd.origin.home_xyz)
        set_usec = cmd.origin_time_usec if cmd.origin_time_usec is not None else clock.time_usec
        return mav.gps_global_origin_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                            set_usec)
    if msg_id == EXTENDED_SYS_STATE:
        return mav.extended_sys_state_encode(0, landed_state(cmd))
    if msg_id == AUTOPILOT_VERSION:
        return mav.autopilot_version_encode(CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                            0, 0, 0x48455454, [0] * 18)
    return None


def _position_target(msg_id, mav, cmd: Commander, clock):
    sp = cmd.last_setpoint
    nan = float("nan")
    mask = 0
    x = y = z = nan
    lat = lon = 0
    alt = nan
    if sp is not None and sp.x_m is not None and sp.y_m is not None:
        zz = sp.z_m if sp.z_m is not None else cmd.state.z_m
        if msg_id == POSITION_TARGET_LOCAL_NED:
            x, y, z = cmd.origin.xy_to_ned(sp.x_m, sp.y_m, zz)
        else:
            la, lo, alt = cmd.world.geo.xy_to_wgs84(sp.x_m, sp.y_m, zz)
            lat, lon = int(round(la * 1e7)), int(round(lo * 1e7))
    else:
        mask |= 0b111
    if sp is None:
        mask = 0b110111111111
    vn = sp.vn_m_s if sp is not None and sp.vn_m_s is not None else 0.0
    ve = sp.ve_m_s if sp is not None and sp.ve_m_s is not None else 0.0
    vd = -sp.vu_m_s if sp is not None and sp.vu_m_s is not None else 0.0
    yaw = yaw_to_heading(sp.yaw_rad) if sp is not None and sp.yaw_rad is not None else nan
    yaw_rate = -sp.yaw_rate_rad_s if sp is not None and sp.yaw_rate_rad_s is not None else 0.0
    mask |= 0b111000000  # no acceleration targets
    if msg_id == POSITION_TARGET_LOCAL_NED:
        return mav.position_target_local_ned_encode(clock.time_boot_ms, 1, mask, x, y, z, vn, ve, vd, 0, 0, 0,
                                                    yaw, yaw_rate)
    return mav.position_target_global_int_encode(clock.time_boot_ms, 5, mask, lat, lon, alt, vn, ve, vd, 0, 0, 0,
                                                 yaw, yaw_rate)
