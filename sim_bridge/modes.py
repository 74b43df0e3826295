"""The vehicle's flight modes, one unit each: when it may be entered, what entering it does, the
setpoint it flies, and how it shows on the wire.

The commander owns the vehicle state and dispatches to the unit of its current mode (`MODE_UNITS`);
each unit is stateless and reads or writes the commander it is given. Numbers and names come from
the one PX4 mode table (hett_uav/px4.py).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from hett_uav import px4
from hett_uav.citynav.geo import heading_to_yaw
from sim_bridge import mission as M
from sim_bridge.dynamics import Setpoint

if TYPE_CHECKING:
    from sim_bridge.commander import Commander

SEV_CRITICAL, SEV_INFO = 2, 6
TAKEOFF_ALT_ACCEPT_M = 0.5
ALT_ACCEPT_M = 0.8
LAND_ALT_SLOW_M = 10.0
MANUAL_TIMEOUT_S = 0.5  # sticks older than this count as centred (and as absent for arming)
MAV_MODE_FLAG_AUTO_ENABLED, MAV_MODE_FLAG_GUIDED_ENABLED = 4, 8


class Mode(enum.Enum):
    """PX4 modes this vehicle flies; each value is its row of the PX4 mode table."""

    POSITION = px4.POSITION
    HOLD = px4.HOLD
    TAKEOFF = px4.TAKEOFF
    MISSION = px4.MISSION
    RTL = px4.RTL
    LAND = px4.LAND
    OFFBOARD = px4.OFFBOARD

    @property
    def custom_mode(self) -> int:
        return self.value.custom_mode

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Mode | None:
        row = px4.by_main_sub(main, sub)
        for m in cls:
            if m.value is row:
                return m
        if main == px4.MAIN_AUTO and sub == 0:  # AUTO without a sub mode: PX4 loiters
            return cls.HOLD
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Mode | None:
        return cls.from_main_sub(*px4.main_sub_of(custom_mode))


@dataclass
class NavTarget:
    """A position to fly to and hold (xy_map), with an optional yaw and speed."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float | None = None
    speed_m_s: float | None = None


def finite(v) -> bool:
    return v is not None and math.isfinite(v)


def land_setpoint(c: Commander, x_m: float, y_m: float, yaw_rad: float | None) -> Setpoint:
    """Descend at MPC_Z_VEL_MAX_DN, then at MPC_LAND_SPEED for the last LAND_ALT_SLOW_M."""
    _, _, ez = c.estimated_xyz()
    height = ez - c.world.ground_level_m
    down = c.params["MPC_LAND_SPEED"] if height < LAND_ALT_SLOW_M else c.params["MPC_Z_VEL_MAX_DN"]
    return Setpoint(x_m, y_m, None, vu_m_s=-down, yaw_rad=yaw_rad)


class FlightMode:
    """One mode's behaviour. Subclasses override what differs from these defaults."""

    mode: Mode
    #: what selecting the mode again while in it does: "accept" (nothing), "reenter", or "enter" (as new)
    reselect = "accept"
    #: HEARTBEAT base_mode GUIDED flag outside the AUTO modes (PX4 sets it for Offboard and Position)
    guided = False
    #: the STATUSTEXT PX4's navigator sends when the mode starts, if any
    entry_text: str | None = None

    @property
    def auto(self) -> bool:
        return self.mode.value.auto

    @property
    def base_mode_flags(self) -> int:
        flags = MAV_MODE_FLAG_AUTO_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED if self.auto else 0
        return flags | (MAV_MODE_FLAG_GUIDED_ENABLED if self.guided else 0)

    def entry_problem(self, c: Commander) -> str | None:
        """Why a client may not switch to this mode now (after saying so), or None."""
        return None

    def arm_problem(self, c: Commander) -> str | None:
        """Why the vehicle may not arm in this mode, or None."""
        return None

    def enter(self, c: Commander, nav: NavTarget | None) -> None:
        """Set up the mode's target on entry (the commander has set the mode and cleared phase and holds)."""

    def setpoint(self, c: Commander) -> Setpoint | None:
        """The setpoint of this step while armed; None = motors idle on the ground."""
        return None

    def landing(self, c: Commander) -> bool:
        """Descending to land (EXTENDED_SYS_STATE landed_state LANDING)."""
        return False

    def taking_off(self, c: Commander) -> bool:
        return False

    def hold_after_disarm(self, c: Commander) -> bool:
        """Whether a disarm drops the vehicle back to Hold (the mode has finished its job)."""
        return False

    def on_landed(self, c: Commander) -> None:
        """The vehicle touched down after a flight (before the auto-disarm)."""


class Hold(FlightMode):
    mode = Mode.HOLD
    reselect = "reenter"

    def enter(self, c, nav):
        s = c.state
        ex, ey, ez = c.estimated_xyz()
        if nav is None:  # as PX4's navigator: hold where braking at MPC_ACC_HOR ends, not behind it
            stop_m = (s.ve_m_s ** 2 + s.vn_m_s ** 2) / (2.0 * c.params["MPC_ACC_HOR"])
            speed = math.hypot(s.ve_m_s, s.vn_m_s)
            if speed > 0.1:
                ex, ey = ex + stop_m * s.ve_m_s / speed, ey + stop_m * s.vn_m_s / speed
        c._nav = nav or NavTarget(ex, ey, ez, s.yaw_rad)

    def setpoint(self, c):
        if c.landed:
            return None  # Hold never takes off (PX4: it stays landed until Takeoff/Mission/Offboard)
        nav = c._nav
        ex, ey, _ = c.estimated_xyz()
        sp = c._go(nav)
        if nav.yaw_rad is None and math.hypot(nav.x_m - ex, nav.y_m - ey) <= 2.0:
            nav.yaw_rad = c.state.yaw_rad
        return sp


class _NeedsPosition(FlightMode):
    def entry_problem(self, c):
        return None if c.gps_valid else "no valid position"


class Takeoff(_NeedsPosition):
    mode = Mode.TAKEOFF

    def enter(self, c, nav):
        ex, ey, _ = c.estimated_xyz()
        c._nav = nav or NavTarget(ex, ey, c.home_xyz[2] + c.params["MIS_TAKEOFF_ALT"], c.state.yaw_rad)

    def setpoint(self, c):
        nav = c._nav
        _, _, ez = c.estimated_xyz()
        if abs(nav.z_m - ez) < TAKEOFF_ALT_ACCEPT_M:
            c.say(SEV_INFO, "Takeoff complete, holding")
            c._enter(Mode.HOLD, NavTarget(nav.x_m, nav.y_m, nav.z_m, nav.yaw_rad))
        return Setpoint(nav.x_m, nav.y_m, nav.z_m, yaw_rad=nav.yaw_rad)

    def taking_off(self, c):
        return True

    def hold_after_disarm(self, c):
        return True


class Land(_NeedsPosition):
    mode = Mode.LAND
    entry_text = "Landing at current position"

    def enter(self, c, nav):
        ex, ey, ez = c.estimated_xyz()
        c._nav = nav or NavTarget(ex, ey, ez, c.state.yaw_rad)

    def setpoint(self, c):
        nav = c._nav
        return land_setpoint(c, nav.x_m, nav.y_m, nav.yaw_rad)

    def landing(self, c):
        return True

    def hold_after_disarm(self, c):
        return True


class Return(_NeedsPosition):
    """Climb to RTL_RETURN_ALT, fly home, descend to RTL_DESCEND_ALT, land (phases in `c._phase`)."""

    mode = Mode.RTL
    entry_text = "Returning to launch"

    def enter(self, c, nav):
        ex, ey, ez = c.estimated_xyz()
        c._phase = "climb"
        c._nav = NavTarget(ex, ey, max(ez, c.home_xyz[2] + c.params["RTL_RETURN_ALT"]), c.state.yaw_rad)

    def setpoint(self, c):
        nav = c._nav
        ex, ey, ez = c.estimated_xyz()
        hx, hy, hz = c.home_xyz
        if c._phase == "climb":
            if ez >= nav.z_m - ALT_ACCEPT_M:
                c._phase = "return"
                nav.x_m, nav.y_m = hx, hy
                nav.yaw_rad = None
            return Setpoint(nav.x_m, nav.y_m, nav.z_m, yaw_rad=nav.yaw_rad)
        if c._phase == "return":
            if math.hypot(hx - ex, hy - ey) <= c.params["NAV_ACC_RAD"]:
                c._phase = "descend"
                nav.z_m = min(nav.z_m, hz + c.params["RTL_DESCEND_ALT"])
                nav.yaw_rad = c.state.yaw_rad
            return c._go(nav)
        if c._phase == "descend":
            if ez <= nav.z_m + ALT_ACCEPT_M:
                c._phase = "land"
            return Setpoint(hx, hy, nav.z_m, yaw_rad=nav.yaw_rad)
        return land_setpoint(c, hx, hy, nav.yaw_rad)

    def landing(self, c):
        return c._phase == "land"

    def hold_after_disarm(self, c):
        return True


class Mission(FlightMode):
    """Fly the uploaded mission item by item (DO items at once; climb first when started on the ground)."""

    mode = Mode.MISSION
    reselect = "enter"

    def entry_problem(self, c):
        if not c.mission.items:
            c.say(SEV_CRITICAL, "Mission denied: no mission uploaded")
            return "no mission"
        return None

    def arm_problem(self, c):
        return None if c.mission.items else "no mission"

    def enter(self, c, nav):
        if c.mission_complete or c.mission.current_seq >= len(c.mission.items):
            c.mission.current_seq = 0
            c.mission_changed = True
        c.mission_complete = False
        c._mission_climb = False
        c._nav = None

    def landing(self, c):
        return c._phase == "land"

    def hold_after_disarm(self, c):
        return c.mission_complete

    def on_landed(self, c):
        it = c._current_item()
        if it is not None and it.command == M.MAV_CMD_NAV_LAND:
            c._item_reached()

    @staticmethod
    def _item_xyz(c: Commander, it: M.MissionItem) -> tuple[float, float, float]:
        ex, ey, _ = c.estimated_xyz()
        relative = it.frame in M.RELATIVE_FRAMES
        if math.isfinite(it.lat_deg) and math.isfinite(it.lon_deg):
            return c.global_to_xy(it.lat_deg, it.lon_deg, it.alt_m, relative)
        return ex, ey, c.global_to_xy(0.0, 0.0, it.alt_m, relative)[2]

    def setpoint(self, c):
        ex, ey, ez = c.estimated_xyz()
        if c.mission_complete:
            if c.landed:
                return None
            if c._nav is None:
                c._nav = NavTarget(ex, ey, ez, c.state.yaw_rad)
            return c._go(c._nav)
        for _ in range(len(c.mission.items) + 1):  # skip DO items instantly
            it = c._current_item()
            if it is None:
                return None
            if it.command == M.MAV_CMD_DO_CHANGE_SPEED:
                if finite(it.param2) and it.param2 > 0:
                    c._mission_speed = min(it.param2, c.params["MPC_XY_VEL_MAX"])
                c._item_reached()
                continue
            if it.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                c._item_reached()
                c._enter(Mode.RTL)
                return MODE_UNITS[Mode.RTL].setpoint(c)
            break
        if c.mission_complete:
            c._nav = NavTarget(ex, ey, ez, c.state.yaw_rad)
            return c._go(c._nav)
        x, y, z = self._item_xyz(c, it)
        if it.command == M.MAV_CMD_NAV_TAKEOFF:
            x, y = (x, y) if math.isfinite(it.lat_deg) else (c.home_xyz[0], c.home_xyz[1])
            z = max(z, c.home_xyz[2] + 1.0)
            if abs(z - ez) < TAKEOFF_ALT_ACCEPT_M or ez > z:
                c._item_reached()
            return Setpoint(ex, ey, z, yaw_rad=c.state.yaw_rad)
        if c.landed or c._mission_climb:
            # PX4 climbs vertically first when a mission starts on the ground
            climb_z = max(z, c.home_xyz[2] + c.params["MIS_TAKEOFF_ALT"])
            if not c._mission_climb:
                c._mission_climb = True
                c._climb_xy = (ex, ey)
            if ez >= climb_z - ALT_ACCEPT_M:
                c._mission_climb = False
            else:
                return Setpoint(c._climb_xy[0], c._climb_xy[1], climb_z, yaw_rad=c.state.yaw_rad)
        if it.command == M.MAV_CMD_NAV_LAND:
            if math.hypot(x - ex, y - ey) > c.params["NAV_ACC_RAD"] and c._phase != "land":
                return c._go(NavTarget(x, y, ez, None, c._mission_speed))
            c._phase = "land"
            return land_setpoint(c, x, y, c.state.yaw_rad)
        yaw = heading_to_yaw(math.radians(it.param4)) if finite(it.param4) else None
        nav = NavTarget(x, y, z, yaw, c._mission_speed)
        radius = it.param2 if it.command == M.MAV_CMD_NAV_WAYPOINT and finite(it.param2) and it.param2 > 0 \
            else c.params["NAV_ACC_RAD"]
        close = math.hypot(x - ex, y - ey) <= radius and abs(z - ez) <= ALT_ACCEPT_M
        if close and it.command != M.MAV_CMD_NAV_LOITER_UNLIM:
            timed = it.command in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME) and finite(it.param1)
            hold_s = max(it.param1, 0.0) if timed else 0.0
            if c._hold_until is None:
                c._hold_until = c.now_s + hold_s
            if c.now_s >= c._hold_until:
                c._item_reached()
        sp = c._go(nav)
        if yaw is None and close:
            sp.yaw_rad = c.state.yaw_rad
        return sp


class Offboard(FlightMode):
    """Fly the client's last SET_POSITION_TARGET_* (the signal rule and loss failsafe are the commander's)."""

    mode = Mode.OFFBOARD
    guided = True

    def entry_problem(self, c):
        if not c.offboard_signal_ok():
            c.say(SEV_CRITICAL, "Offboard denied: no fresh setpoint")
            return "no fresh offboard setpoint"
        return None

    def arm_problem(self, c):
        return None if c.offboard_signal_ok() else "no offboard setpoints"

    def setpoint(self, c):
        return c._offboard_sp


class Position(FlightMode):
    """Sticks (MANUAL_CONTROL) command velocities; centred sticks hold the position."""

    mode = Mode.POSITION
    guided = True

    def arm_problem(self, c):
        """PX4 arms in Position only with stick input (MANUAL_CONTROL) present."""
        return None if c.now_s - c._manual_last <= MANUAL_TIMEOUT_S else "no manual control input"

    def enter(self, c, nav):
        ex, ey, ez = c.estimated_xyz()
        c._nav = NavTarget(ex, ey, ez, c.state.yaw_rad)
        c._manual = (0.0, 0.0, 0.5, 0.0)

    def setpoint(self, c):
        nav = c._nav
        x, y, z, r = c._manual
        if c.now_s - c._manual_last > MANUAL_TIMEOUT_S:
            x, y, z, r = 0.0, 0.0, 0.5, 0.0
        ex, ey, ez = c.estimated_xyz()
        if abs(x) < 0.05 and abs(y) < 0.05 and abs(z - 0.5) < 0.05 and abs(r) < 0.05:
            if nav is None:
                nav = c._nav = NavTarget(ex, ey, ez, c.state.yaw_rad)
            return Setpoint(nav.x_m, nav.y_m, nav.z_m, yaw_rad=nav.yaw_rad)
        c._nav = None
        yaw = c.state.yaw_rad
        p = c.params
        v = p["MPC_XY_CRUISE"]
        ve = v * (x * math.cos(yaw) + y * math.sin(yaw))
        vn = v * (x * math.sin(yaw) - y * math.cos(yaw))
        vu = (z - 0.5) * 2.0 * (p["MPC_Z_VEL_MAX_UP"] if z > 0.5 else p["MPC_Z_VEL_MAX_DN"])
        return Setpoint(ve_m_s=ve, vn_m_s=vn, vu_m_s=vu,
                        yaw_rate_rad_s=-r * math.radians(p["MPC_YAWRAUTO_MAX"]))


#: The unit of every mode the vehicle flies.
MODE_UNITS: dict[Mode, FlightMode] = {u.mode: u for u in (Hold(), Takeoff(), Land(), Return(), Mission(),
                                                           Offboard(), Position())}
