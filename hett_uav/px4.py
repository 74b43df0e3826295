"""PX4 flight modes on the wire: one table of main/sub modes, their names and how a client selects them.

PX4 packs its mode into HEARTBEAT.custom_mode as `main << 16 | sub << 24` (px4_custom_mode.h) and
accepts MAV_CMD_DO_SET_MODE with param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main, param3 = sub.
The agent (onboard/link.py), the software vehicle (sim_bridge/commander.py) and the mission runner
(onboard/missions.py) all take their numbers and names from here, so they cannot disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

MAV_CMD_DO_SET_MODE = 176
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

# px4_custom_mode.h: main modes
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
# ... and the sub modes of AUTO
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = 1, 2, 3, 4, 5, 6


def custom_mode_of(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 (main, sub) mode."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def main_sub_of(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT.custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


@dataclass(frozen=True)
class Px4Mode:
    """One PX4 flight mode: its numbers and its names in PX4, MAVProxy/pymavlink and QGroundControl."""

    name: str  # this project's name (logs, summaries, STATUSTEXT)
    main: int
    sub: int
    px4_name: str  # PX4's commander / `commander mode` name
    mavproxy_name: str  # what MAVProxy's `mode` command takes and pymavlink's flightmode shows
    qgc_name: str  # QGroundControl's flight-mode menu
    auto: bool  # an AUTO mode: the navigator flies it (HEARTBEAT base_mode AUTO/GUIDED flags)

    @property
    def custom_mode(self) -> int:
        return custom_mode_of(self.main, self.sub)

    def do_set_mode_params(self) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE params 1-3 that select this mode."""
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.main), float(self.sub)


MANUAL = Px4Mode("MANUAL", MAIN_MANUAL, 0, "MANUAL", "MANUAL", "Manual", False)
ALTCTL = Px4Mode("ALTCTL", MAIN_ALTCTL, 0, "ALTCTL", "ALTCTL", "Altitude", False)
POSITION = Px4Mode("POSITION", MAIN_POSCTL, 0, "POSCTL", "POSCTL", "Position", False)
TAKEOFF = Px4Mode("TAKEOFF", MAIN_AUTO, SUB_AUTO_TAKEOFF, "AUTO_TAKEOFF", "TAKEOFF", "Takeoff", True)
HOLD = Px4Mode("HOLD", MAIN_AUTO, SUB_AUTO_LOITER, "AUTO_LOITER", "LOITER", "Hold", True)
MISSION = Px4Mode("MISSION", MAIN_AUTO, SUB_AUTO_MISSION, "AUTO_MISSION", "MISSION", "Mission", True)
RTL = Px4Mode("RTL", MAIN_AUTO, SUB_AUTO_RTL, "AUTO_RTL", "RTL", "Return", True)
LAND = Px4Mode("LAND", MAIN_AUTO, SUB_AUTO_LAND, "AUTO_LAND", "LAND", "Land", True)
ACRO = Px4Mode("ACRO", MAIN_ACRO, 0, "ACRO", "ACRO", "Acro", False)
OFFBOARD = Px4Mode("OFFBOARD", MAIN_OFFBOARD, 0, "OFFBOARD", "OFFBOARD", "Offboard", False)
STABILIZED = Px4Mode("STABILIZED", MAIN_STABILIZED, 0, "STABILIZED", "STABILIZED", "Stabilized", False)

#: Every mode this project names, in PX4's main-mode order.
MODES: tuple[Px4Mode, ...] = (MANUAL, ALTCTL, POSITION, TAKEOFF, HOLD, MISSION, RTL, LAND, ACRO, OFFBOARD,
                              STABILIZED)
_BY_CUSTOM = {m.custom_mode: m for m in MODES}
_BY_NAME = {n.upper(): m for m in MODES for n in (m.name, m.px4_name, m.mavproxy_name, m.qgc_name)}


def by_custom_mode(custom_mode: int | None) -> Px4Mode | None:
    """The mode a HEARTBEAT.custom_mode reports, or None for one this table lacks."""
    return None if custom_mode is None else _BY_CUSTOM.get(int(custom_mode))


def by_main_sub(main: int, sub: int) -> Px4Mode | None:
    return _BY_CUSTOM.get(custom_mode_of(main, sub))


def by_name(name: str) -> Px4Mode | None:
    """A mode by any of its names (ours, PX4's, MAVProxy's, QGroundControl's), case-insensitive."""
    return _BY_NAME.get(name.strip().upper())


def mode_name(custom_mode: int | None) -> str:
    """This project's name of a HEARTBEAT.custom_mode ("UNKNOWN" before any heartbeat)."""
    if custom_mode is None:
        return "UNKNOWN"
    mode = by_custom_mode(custom_mode)
    return mode.name if mode is not None else f"custom {custom_mode}"
