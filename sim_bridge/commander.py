"""Arming, commands, navigation and failsafes: the PX4-flavoured brain of the vehicle.

The commander owns the true vehicle state and steps it every sim tick: it takes the setpoint of the
active mode's unit (sim_bridge/modes.py: Hold, Takeoff, Land, RTL, Mission, Offboard, Position), runs the
point-mass dynamics, the battery and the failsafe checks. Everything it reads from the outside arrives
through methods (`command`, `set_mode`, `offboard_input`, `gcs_heartbeat`, `manual_input`); everything it
announces goes to `events` (STATUSTEXT) and `reached` (MISSION_ITEM_REACHED), which the telemetry layer
drains.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from hett_uav.citynav.geo import MapNed, heading_to_yaw, wrap_pi
from hett_uav.px4 import MAV_CMD_DO_SET_MODE
from sim_bridge import mission as M
from sim_bridge.dynamics import Battery, Disturbances, Limits, PointMass, Setpoint, VehicleState
from sim_bridge.modes import MODE_UNITS, FlightMode, Mode, NavTarget, finite as _finite
from sim_bridge.params import ParamStore

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

SEV_EMERGENCY, SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 0, 2, 4, 5, 6
FORCE_MAGIC = 21196
GPS_VALID_AFTER_S = 1.0
MAX_ALT_M = 1.0e5


def _on_globe(lat_deg: float, lon_deg: float) -> bool:
    return -90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0


def _as_int(v: float, default: int = 0) -> int:
    """A command parameter as an int; NaN/inf ("unset") gives the default."""
    return int(round(v)) if _finite(v) else default


class Commander:
    """The vehicle's modes, commands, navigation and failsafes over a point-mass model."""

    def __init__(self, world, params: ParamStore, start_x_m: float, start_y_m: float, start_yaw_rad: float,
                 seed: int = 0, wall_clock: Callable[[], float] = time.monotonic):
        self.world = world
        self.wall_clock = wall_clock
        self.params = params
        self.state = VehicleState(start_x_m, start_y_m, world.ground_level_m, wrap_pi(start_yaw_rad))
        self.model = PointMass(world.ground_level_m)
        self.battery = Battery(remaining=params["SIM_BAT_START"])
        self.dist = Disturbances(np.random.default_rng(seed))
        self.origin = MapNed(world.geo, start_x_m, start_y_m, world.ground_level_m)
        #: sim time (us) the origin was first announced: GPS_GLOBAL_ORIGIN's time_usec, as PX4's ref_timestamp
        self.origin_time_usec: int | None = None
        self.home_xyz = (start_x_m, start_y_m, world.ground_level_m)
        self.home_version = 0
        self.armed = False
        self.mode = Mode.HOLD
        self._user_mode = Mode.HOLD  # the mode a client chose; a failsafe overrides it until disarm
        self.now_s = 0.0
        self.mission = M.MissionStore()
        self.events: list[tuple[int, str]] = []
        self.reached: list[int] = []
        self.mission_changed = True
        self.mission_complete = False
        self._nav: NavTarget | None = None
        self._phase = ""
        self._landed_since: float | None = None
        self._armed_at = 0.0
        self._took_off = False
        self._mission_speed: float | None = None
        self._hold_until: float | None = None
        self._mission_climb = False
        self._offboard_sp: Setpoint | None = None
        self._offboard_last = -math.inf
        self._offboard_last_wall = -math.inf
        self._gcs_last: float | None = None
        self._gcs_lost = False
        self._fence_breached = False
        self._bat_level = 0
        self._manual = (0.0, 0.0, 0.5, 0.0)
        self._manual_last = -math.inf
        self.last_setpoint: Setpoint | None = None
        self.failsafe_active = False
        self.comm_errors = 0
        self.comm_drop_rate_cpct = 0
        self.setpoints_refused = 0

    # ---------------------------------------------------------------- helpers
    def say(self, severity: int, text: str) -> None:
        self.events.append((severity, text))

    @property
    def gps_valid(self) -> bool:
        return self.now_s >= GPS_VALID_AFTER_S

    @property
    def landed(self) -> bool:
        return self.state.on_ground

    @property
    def landing(self) -> bool:
        """Descending to land: Land mode, or the last phase of Return or of a mission's land item."""
        return self.unit.landing(self)

    @property
    def unit(self) -> FlightMode:
        """The behaviour of the current mode (sim_bridge/modes.py)."""
        return MODE_UNITS[self.mode]

    def estimated_xyz(self) -> tuple[float, float, float]:
        e = self.dist.gps_err
        s = self.state
        return (s.x_m + float(e[0]), s.y_m + float(e[1]), s.z_m + float(e[2]))

    def home_amsl_m(self) -> float:
        return self.world.geo.xy_to_wgs84(*self.home_xyz)[2]

    def global_to_xy(self, lat_deg: float, lon_deg: float, alt_m: float, relative: bool) -> tuple[float, float, float]:
        """A global position (alt AMSL, or above home when `relative`) -> xy_map."""
        alt_amsl = alt_m + self.home_amsl_m() if relative else alt_m
        return self.world.geo.wgs84_to_xy(lat_deg, lon_deg, alt_amsl)

    def fence_problem(self, x_m: float, y_m: float, z_m: float) -> str | None:
        """Why a point is outside the geofence, or None."""
        p = self.params
        if p["SIM_GF_MAP"] and not self.world.contains_xy(x_m, y_m, p["SIM_GF_MARGIN"]):
            return "outside map bounds"
        from_home_m = math.hypot(x_m - self.home_xyz[0], y_m - self.home_xyz[1])
        if p["GF_MAX_HOR_DIST"] > 0 and from_home_m > p["GF_MAX_HOR_DIST"]:
            return "beyond GF_MAX_HOR_DIST"
        if p["GF_MAX_VER_DIST"] > 0 and z_m - self.world.ground_level_m > p["GF_MAX_VER_DIST"]:
            return "above GF_MAX_VER_DIST"
        return None

    @property
    def fence_breached(self) -> bool:
        return self._fence_breached

    def limits(self) -> Limits:
        p = self.params
        return Limits(p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"], p["MPC_ACC_HOR"],
                      p["MPC_ACC_UP_MAX"], math.radians(p["MPC_YAWRAUTO_MAX"]))

    def prearm_problem(self) -> str | None:
        if not self.gps_valid:
            return "no valid position"
        if self.home_xyz is None:
            return "home not set"
        s = self.state
        why = self.fence_problem(s.x_m, s.y_m, s.z_m)
        if why:
            return f"geofence: {why}"
        if self.battery.remaining <= self.params["BAT_CRIT_THR"]:
            return "battery critical"
        return self.unit.arm_problem(self)

    def offboard_signal_ok(self) -> bool:
        """PX4's OffboardChecks: the last setpoint is fresher than COM_OF_LOSS_T (one is enough).

        Entry and loss share the rule; the signal counts as lost only once SIM_OF_LOSS_WALL of wall time
        has also passed without a setpoint (see docs/sim_bridge.md, Offboard).
        """
        p = self.params
        return (self.now_s - self._offboard_last < p["COM_OF_LOSS_T"]
                or self.wall_clock() - self._offboard_last_wall < p["SIM_OF_LOSS_WALL"])

    # ---------------------------------------------------------------- arming
    def arm(self, force: bool = False) -> tuple[int, str]:
        if self.armed:
            return MAV_RESULT_ACCEPTED, ""
        why = None if force else self.prearm_problem()
        if why:
            self.say(SEV_CRITICAL, f"Preflight Fail: {why}")
            return MAV_RESULT_TEMPORARILY_REJECTED, why  # as PX4's commander answers a failed arm
        self.armed = True
        self._armed_at = self.now_s
        self._took_off = not self.landed
        self._landed_since = None
        self.set_home(*self.estimated_xyz())
        self.mission_complete = False
        self.say(SEV_INFO, "Armed by external command")
        return MAV_RESULT_ACCEPTED, ""

    def disarm(self, force: bool = False, reason: str = "external command") -> tuple[int, str]:
        if not self.armed:
            return MAV_RESULT_ACCEPTED, ""
        if not self.landed and not force:
            self.say(SEV_CRITICAL, "Disarming denied: not landed")
            return MAV_RESULT_DENIED, "not landed"
        self.armed = False
        self._offboard_sp = None
        self._mission_speed = None
        ended_failsafe = self.failsafe_active
        self.failsafe_active = False
        self.say(SEV_INFO, f"Disarmed by {reason}")
        if ended_failsafe and self._user_mode != self.mode:
            self._enter(self._user_mode)  # PX4: with the failsafe over, the mode the user chose is back
        if self.unit.hold_after_disarm(self):
            self._enter(Mode.HOLD)
        return MAV_RESULT_ACCEPTED, ""

    def set_home(self, x_m: float, y_m: float, z_m: float) -> None:
        self.home_xyz = (x_m, y_m, z_m)
        self.home_version += 1

    # ---------------------------------------------------------------- modes
    def set_mode(self, mode: Mode, reason: str = "") -> tuple[int, str]:
        """Switch mode if the vehicle can fly it now (a client's mode change ends a failsafe).

        Disarmed, every mode is accepted, as PX4 keeps it as the user's intention; arming checks it.
        """
        unit = MODE_UNITS[mode]
        if mode == self.mode and unit.reselect != "enter":
            if unit.reselect == "reenter":
                self._enter(mode)
            return MAV_RESULT_ACCEPTED, ""
        why = unit.entry_problem(self) if self.armed else None
        if why:
            return MAV_RESULT_DENIED, why
        self._enter(mode)
        self._user_mode = mode
        self.failsafe_active = False
        return MAV_RESULT_ACCEPTED, ""

    def _enter(self, mode: Mode, nav: NavTarget | None = None) -> None:
        self.mode = mode
        self._phase = ""
        self._hold_until = None
        if not self.failsafe_active:
            self._user_mode = mode
        unit = MODE_UNITS[mode]
        unit.enter(self, nav)
        if unit.entry_text:
            self.say(SEV_INFO, unit.entry_text)

    # ---------------------------------------------------------------- commands
    def command(self, cmd: int, p: list[float], frame: int = 0, is_int: bool = False,
                x_int: int | None = None, y_int: int | None = None) -> tuple[int, str]:
        """Run a COMMAND_LONG / COMMAND_INT; returns (MAV_RESULT, why)."""
        if cmd == 400:  # COMPONENT_ARM_DISARM
            force = _as_int(p[1]) == FORCE_MAGIC
            return self.arm(force) if _as_int(p[0]) == 1 else self.disarm(force)
        if cmd == MAV_CMD_DO_SET_MODE:
            if not _as_int(p[0]) & 1:
                return MAV_RESULT_UNSUPPORTED, "only custom modes"
            mode = Mode.from_main_sub(_as_int(p[1]), _as_int(p[2]))
            if mode is None:
                self.say(SEV_CRITICAL, f"Mode {_as_int(p[1])}/{_as_int(p[2])} not available")
                return MAV_RESULT_DENIED, "mode not available"
            return self.set_mode(mode)
        if cmd == 22:  # NAV_TAKEOFF
            return self._cmd_takeoff(p, is_int, x_int, y_int)
        if cmd == 21:  # NAV_LAND (PX4 accepts it on the ground too: the mode changes)
            return self.set_mode(Mode.LAND)
        if cmd == 20:  # NAV_RETURN_TO_LAUNCH
            if self.armed and self.landed:
                return MAV_RESULT_DENIED, "not flying"
            return self.set_mode(Mode.RTL)
        if cmd == 192:  # DO_REPOSITION
            return self._cmd_reposition(p, frame, is_int, x_int, y_int)
        if cmd == 178:  # DO_CHANGE_SPEED
            speed = p[1]
            if not _finite(speed) or speed < 0:
                return MAV_RESULT_ACCEPTED, ""
            if _as_int(p[0], 1) in (0, 1):
                speed = min(speed, self.params["MPC_XY_VEL_MAX"])
                self._mission_speed = speed
                if self._nav is not None:
                    self._nav.speed_m_s = speed
                return MAV_RESULT_ACCEPTED, ""
            if _as_int(p[0], 1) in (2, 3):
                name = "MPC_Z_VEL_MAX_UP" if _as_int(p[0]) == 2 else "MPC_Z_VEL_MAX_DN"
                d = self.params.definition(name)
                self.params.set(name, min(max(speed, d.min_value), d.max_value))
                return MAV_RESULT_ACCEPTED, ""
            return MAV_RESULT_DENIED, "unknown speed type"
        if cmd == 300:  # MISSION_START
            if not self.mission.items:
                self.say(SEV_CRITICAL, "Mission start denied: no valid mission")
                return MAV_RESULT_DENIED, "no mission"
            first = _as_int(p[0])
            if 0 < first < len(self.mission.items):
                self.mission.current_seq = first
                self.mission_complete = False
                self.mission_changed = True
            return self.set_mode(Mode.MISSION)
        if cmd == 224:  # DO_SET_MISSION_CURRENT
            return self.set_mission_current(_as_int(p[0], -1))
        return MAV_RESULT_UNSUPPORTED, "unsupported command"

    def set_mission_current(self, seq: int) -> tuple[int, str]:
        if not 0 <= seq < len(self.mission.items):
            return MAV_RESULT_DENIED, f"no mission item {seq}"
        self.mission.current_seq = seq
        self.mission_complete = False
        self.mission_changed = True
        self._mission_climb = False
        self._hold_until = None
        return MAV_RESULT_ACCEPTED, ""

    def _xy_from_command(self, p, is_int, x_int, y_int) -> tuple[float, float] | None:
        """(lat_deg, lon_deg) of a command, None when it gives none; ValueError when off the globe."""
        if is_int:
            if x_int in (None, 0) and y_int in (None, 0):
                return None
            ll = x_int / 1e7, y_int / 1e7
        elif _finite(p[4]) and _finite(p[5]) and not (p[4] == 0 and p[5] == 0):
            ll = p[4], p[5]
        else:
            return None
        if not _on_globe(*ll):
            raise ValueError(f"latitude/longitude {ll[0]}, {ll[1]} off the globe")
        return ll

    def _cmd_takeoff(self, p, is_int, x_int, y_int) -> tuple[int, str]:
        if not self.armed:
            self.say(SEV_CRITICAL, "Takeoff denied: disarmed")
            return MAV_RESULT_DENIED, "not armed"
        if not self.landed and self.mode != Mode.TAKEOFF:
            return MAV_RESULT_DENIED, "already flying"
        ex, ey, ez = self.estimated_xyz()
        z = self.home_xyz[2] + self.params["MIS_TAKEOFF_ALT"]
        if _finite(p[6]) and abs(p[6]) > MAX_ALT_M:
            raise ValueError(f"takeoff altitude {p[6]} m out of range")
        if _finite(p[6]):
            z_req = self.world.geo.wgs84_to_xy(*self.world.geo.xy_to_wgs84(ex, ey, 0.0)[:2], p[6])[2]
            if z_req < self.home_xyz[2] + 1.0:
                self.say(SEV_WARNING, "Takeoff alt below home: using MIS_TAKEOFF_ALT")
            else:
                z = z_req
        yaw = heading_to_yaw(math.radians(p[3])) if _finite(p[3]) else self.state.yaw_rad
        why = self.fence_problem(ex, ey, z)
        if why:
            self.say(SEV_CRITICAL, f"Takeoff denied: target {why}")
            return MAV_RESULT_DENIED, why
        self._enter(Mode.TAKEOFF, NavTarget(ex, ey, z, yaw))
        self.say(SEV_INFO, "Takeoff to %.1f m above home" % (z - self.home_xyz[2]))
        return MAV_RESULT_ACCEPTED, ""

    def _cmd_reposition(self, p, frame, is_int, x_int, y_int) -> tuple[int, str]:
        if frame not in (0, 5, 6, 3):
            return MAV_RESULT_UNSUPPORTED, f"frame {frame}"
        if not self.armed or self.landed:
            self.say(SEV_CRITICAL, "Reposition denied: not flying")
            return MAV_RESULT_DENIED, "not flying"
        ex, ey, ez = self.estimated_xyz()
        ll = self._xy_from_command(p, is_int, x_int, y_int)
        if _finite(p[6]) and abs(p[6]) > MAX_ALT_M:
            raise ValueError(f"reposition altitude {p[6]} m out of range")
        relative = frame in (3, 6)
        if ll is None:
            x, y = ex, ey
        else:
            x, y, _ = self.global_to_xy(ll[0], ll[1], 0.0, False)
        z = self.global_to_xy(0.0, 0.0, p[6], relative)[2] if _finite(p[6]) else ez
        if ll is not None:
            z = self.global_to_xy(ll[0], ll[1], p[6], relative)[2] if _finite(p[6]) else ez
        why = self.fence_problem(x, y, z)
        if why:
            self.say(SEV_CRITICAL, f"Reposition denied: target {why}")
            return MAV_RESULT_DENIED, why
        yaw = heading_to_yaw(math.radians(p[3])) if _finite(p[3]) else None
        speed = p[0] if _finite(p[0]) and p[0] > 0 else None
        self._enter(Mode.HOLD, NavTarget(x, y, z, yaw, speed))
        return MAV_RESULT_ACCEPTED, ""

    # ---------------------------------------------------------------- inputs
    def offboard_input(self, sp: Setpoint) -> None:
        """A setpoint from SET_POSITION_TARGET_* (xy_map); its time is what PX4's offboard rule checks."""
        if not sp.is_finite():
            raise ValueError("setpoint not finite")
        self._offboard_sp = sp
        self._offboard_last = self.now_s
        self._offboard_last_wall = self.wall_clock()

    def gcs_heartbeat(self) -> None:
        self._gcs_last = self.now_s
        if self._gcs_lost:
            self._gcs_lost = False
            self.say(SEV_INFO, "Data link regained")

    def manual_input(self, x: float, y: float, z: float, r: float) -> None:
        """MANUAL_CONTROL sticks, normalised: x forward, y right, z throttle 0..1 (0.5 = hold), r yaw."""
        self._manual = (x, y, z, r)
        self._manual_last = self.now_s

    # ---------------------------------------------------------------- step
    def step(self, now_s: float, dt_s: float) -> None:
        self.now_s = now_s
        p = self.params
        self.dist.step(dt_s, p["SIM_WIND_SPD"], p["SIM_WIND_DIR"], p["SIM_GPS_NOISE"])
        sp = self._setpoint() if self.armed else None
        if sp is not None and not sp.is_finite():
            # last line of defence: never integrate NaN/Inf into the state; hold where we are instead
            self.setpoints_refused += 1
            self.say(SEV_CRITICAL, f"Setpoint not finite in {self.mode.name}: holding")
            self._enter(Mode.HOLD)
            self.failsafe_active = True
            sp = self._setpoint()
        self.last_setpoint = sp
        self.model.step(self.state, sp, self.limits(), dt_s, self.armed, self.dist)
        self.battery.step(dt_s, self.armed and not self.landed, p["SIM_BAT_FLIGHT_S"])
        if self.armed and not self.landed:
            self._took_off = True
        self._check_landing()
        if self.armed:
            self._check_failsafes()

    def _check_landing(self) -> None:
        if not self.armed:
            self._landed_since = None
            return
        if not self.landed:
            self._landed_since = None
            return
        if self._landed_since is None:
            self._landed_since = self.now_s
            if self._took_off:
                self.say(SEV_INFO, "Landing detected")
                self.unit.on_landed(self)
        t_land, t_pre = self.params["COM_DISARM_LAND"], self.params["COM_DISARM_PRFLT"]
        if self._took_off and t_land >= 0 and self.now_s - self._landed_since >= t_land:
            self.disarm(reason="auto disarm on land")
        elif not self._took_off and t_pre >= 0 and self.now_s - self._armed_at >= t_pre:
            self.disarm(reason="auto preflight disarming")

    def _failsafe(self, action: str, why: str) -> None:
        self.say(SEV_CRITICAL, f"Failsafe: {why}, {action}")
        if not self.failsafe_active:
            self._user_mode = self.mode
        self.failsafe_active = True
        if action == "Land":
            self._enter(Mode.LAND)
        elif action == "Return":
            self._enter(Mode.RTL)
        elif action == "Hold":
            self._enter(Mode.HOLD)

    def _check_failsafes(self) -> None:
        p = self.params
        if self.mode == Mode.OFFBOARD and not self.offboard_signal_ok():
            act = {3: "Return", 4: "Land", 5: "Hold"}[int(p["COM_OBL_RC_ACT"])]
            if self.landed and act == "Return":
                act = "Hold"
            self._failsafe(act, "offboard signal lost")
        if self._gcs_last is not None and not self._gcs_lost and self.now_s - self._gcs_last > p["COM_DL_LOSS_T"]:
            self._gcs_lost = True
            act = {0: "", 1: "Hold", 2: "Return", 3: "Land"}[int(p["NAV_DLL_ACT"])]
            if act and not self.landed:
                self._failsafe(act, "data link lost")
            else:
                self.say(SEV_WARNING, "Data link lost")
        why = self.fence_problem(*self.estimated_xyz()) if not self.landed else None
        if why and not self._fence_breached:
            self._fence_breached = True
            act = {0: "", 1: "", 2: "Hold", 3: "Return", 5: "Land"}[int(p["GF_ACTION"])]
            if int(p["GF_ACTION"]) == 0:
                pass  # fence off: breaches only drop the SYS_STATUS geofence health bit
            elif act:
                self._failsafe(act, f"geofence violated ({why})")
            else:
                self.say(SEV_CRITICAL, f"Geofence violated ({why})")
        elif not why and self._fence_breached:
            self._fence_breached = False
        rem = self.battery.remaining
        level = (3 if rem <= p["BAT_EMERGEN_THR"] else 2 if rem <= p["BAT_CRIT_THR"]
                 else 1 if rem <= p["BAT_LOW_THR"] else 0)
        if level > self._bat_level:
            self._bat_level = level
            if level == 1:
                self.say(SEV_WARNING, "Low battery level")
            elif level == 2:
                act = {0: "", 2: "Land", 3: "Return"}[int(p["COM_LOW_BAT_ACT"])]
                if act and not self.landed and self.mode not in (Mode.LAND,):
                    self._failsafe(act, "battery critical")
                else:
                    self.say(SEV_CRITICAL, "Critical battery level")
            elif level == 3 and not self.landed and self.mode != Mode.LAND:
                self._failsafe("Land", "battery emergency")

    # ---------------------------------------------------------------- navigation
    def _travel_yaw(self, nav: NavTarget) -> float:
        if nav.yaw_rad is not None:
            return nav.yaw_rad
        ex, ey, _ = self.estimated_xyz()
        if math.hypot(nav.x_m - ex, nav.y_m - ey) > 2.0:
            return math.atan2(nav.y_m - ey, nav.x_m - ex)
        return self.state.yaw_rad

    def _go(self, nav: NavTarget) -> Setpoint:
        cruise = nav.speed_m_s or self._mission_speed or self.params["MPC_XY_CRUISE"]
        return Setpoint(nav.x_m, nav.y_m, nav.z_m, yaw_rad=self._travel_yaw(nav), speed_xy_m_s=cruise)

    def _setpoint(self) -> Setpoint | None:
        return self.unit.setpoint(self)

    # ---------------------------------------------------------------- mission
    def _current_item(self) -> M.MissionItem | None:
        seq = self.mission.current_seq
        return self.mission.items[seq] if 0 <= seq < len(self.mission.items) else None

    def _item_reached(self) -> None:
        seq = self.mission.current_seq
        self.reached.append(seq)
        self._hold_until = None
        self._mission_climb = False
        if seq + 1 >= len(self.mission.items):
            self.mission_complete = True
            self.say(SEV_INFO, "Mission finished")
        else:
            self.mission.current_seq = seq + 1
        self.mission_changed = True

    def mission_changed_by_upload(self) -> None:
        self.mission_complete = False
        self.mission_changed = True
        if self.mode == Mode.MISSION:
            self._enter(Mode.HOLD)

    def mission_upload_blocker(self) -> str | None:
        return "mission running" if self.mode == Mode.MISSION and self.armed and not self.landed else None
