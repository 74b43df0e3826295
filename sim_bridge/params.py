"""The vehicle's parameters (PX4 names where PX4 has one, `SIM_*` for the simulator's own).

Each parameter really steers the vehicle: the commander, dynamics and failsafes read them every step.
Integers travel as PX4 sends them: MAV_PARAM_TYPE_INT32 with the int's bytes in the float field.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from hett_uav.errors import HettError

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


class ParamError(HettError):
    """An unknown parameter name or a value outside its range."""


@dataclass(frozen=True)
class ParamDef:
    name: str
    default: float
    min_value: float
    max_value: float
    is_int: bool
    description: str
    choices: tuple[int, ...] | None = None
    read_only: bool = False  # fixed at boot (ParamStore's `fixed`); PARAM_SET is refused


def _f(name, default, lo, hi, desc, read_only=False):
    return ParamDef(name, float(default), float(lo), float(hi), False, desc, None, read_only)


def _i(name, default, lo, hi, desc, choices=None):
    return ParamDef(name, float(default), float(lo), float(hi), True, desc, choices)


#: Every parameter, in the order PARAM_REQUEST_LIST sends them.
PARAM_DEFS: tuple[ParamDef, ...] = (
    _f("MIS_TAKEOFF_ALT", 2.5, 0.5, 500.0, "takeoff altitude above home when the command gives none (m)"),
    _f("MPC_XY_CRUISE", 5.0, 0.5, 20.0, "horizontal speed in auto modes: takeoff, mission, goto, RTL (m/s)"),
    _f("MPC_XY_VEL_MAX", 12.0, 0.5, 20.0, "horizontal speed limit in every mode, offboard included (m/s)"),
    _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "climb speed limit (m/s)"),
    _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "descent speed limit (m/s)"),
    _f("MPC_ACC_HOR", 3.0, 0.5, 15.0, "horizontal acceleration limit (m/s^2)"),
    _f("MPC_ACC_UP_MAX", 4.0, 0.5, 15.0, "vertical acceleration limit (m/s^2)"),
    _f("MPC_YAWRAUTO_MAX", 45.0, 5.0, 360.0, "yaw rate limit (deg/s)"),
    _f("MPC_LAND_SPEED", 0.7, 0.2, 3.0, "final landing descent speed (m/s)"),
    _f("NAV_ACC_RAD", 2.0, 0.05, 200.0, "mission / goto acceptance radius (m)"),
    _f("COM_OF_LOSS_T", 1.0, 0.1, 60.0, "offboard setpoint loss timeout (s, sim time)"),
    _f("SIM_OF_LOSS_WALL", 0.3, 0.0, 10.0, "offboard loss also needs this long without a setpoint in wall time "
       "(s): at a speedup K a client cannot be K times as punctual"),
    _i("COM_OBL_RC_ACT", 5, 3, 5, "offboard loss action: 3 Return, 4 Land, 5 Hold", (3, 4, 5)),
    _i("COM_DL_LOSS_T", 10, 1, 300, "datalink (GCS heartbeat) loss timeout (s, sim time)"),
    _i("NAV_DLL_ACT", 0, 0, 3, "datalink loss action: 0 off, 1 Hold, 2 Return, 3 Land", (0, 1, 2, 3)),
    _f("COM_DISARM_LAND", 2.0, -1.0, 20.0, "auto-disarm this long after landing (s; <0 off)"),
    _f("COM_DISARM_PRFLT", 10.0, -1.0, 60.0, "auto-disarm if armed on the ground without takeoff (s; <0 off)"),
    _i("GF_ACTION", 2, 0, 5, "geofence breach action: 0 none, 1 warn, 2 Hold, 3 Return, 5 Land", (0, 1, 2, 3, 5)),
    _f("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, "fence: horizontal distance from home (m; 0 off)"),
    _f("GF_MAX_VER_DIST", 120.0, 0.0, 1000.0, "fence: height above the map ground level (m; 0 off)"),
    _i("SIM_GF_MAP", 1, 0, 1, "fence: stay inside the map bounds plus SIM_GF_MARGIN", (0, 1)),
    _f("SIM_GF_MARGIN", 20.0, 0.0, 1000.0, "fence: margin around the map bounds (m)"),
    _f("BAT_LOW_THR", 0.15, 0.05, 0.5, "battery low warning (fraction remaining)"),
    _f("BAT_CRIT_THR", 0.07, 0.04, 0.5, "battery critical: COM_LOW_BAT_ACT runs (fraction)"),
    _f("BAT_EMERGEN_THR", 0.05, 0.02, 0.5, "battery emergency: land now (fraction)"),
    _i("COM_LOW_BAT_ACT", 3, 0, 3, "critical battery action: 0 warn, 2 Land, 3 Return", (0, 2, 3)),
    _f("RTL_RETURN_ALT", 30.0, 0.0, 500.0, "return altitude above home (m)"),
    _f("RTL_DESCEND_ALT", 10.0, 2.0, 500.0, "fast descent ends this high above home, then land speed (m)"),
    _f("SIM_BAT_FLIGHT_S", 1800.0, 10.0, 36000.0, "flight time from full to empty while armed (s)"),
    _f("SIM_BAT_START", 1.0, 0.0, 1.0, "battery fraction at boot"),
    _f("SIM_WIND_SPD", 0.0, 0.0, 15.0, "mean wind speed (m/s), seeded gusts"),
    _f("SIM_WIND_DIR", 0.0, -180.0, 180.0, "wind direction it blows towards, compass (deg)"),
    _f("SIM_GPS_NOISE", 0.0, 0.0, 10.0, "position estimate noise, 1-sigma (m), seeded"),
    _i("MAV_SYS_ID", 1, 1, 250, "MAVLink system id (applies at the next boot)"),
    _f("SIM_SPEEDUP", 1.0, 0.0, 1.0e6, "sim seconds per wall second the vehicle runs at (0 = unpaced, as fast "
       "as the CPU allows); read-only, set by `--speedup` at boot (ArduPilot SITL's name)", read_only=True),
)

_BY_NAME = {p.name: p for p in PARAM_DEFS}
_INDEX = {p.name: i for i, p in enumerate(PARAM_DEFS)}


def encode_value(pdef: ParamDef, value: float) -> tuple[float, int]:
    """(param_value, param_type) as PX4 puts them on the wire."""
    if pdef.is_int:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], MAV_PARAM_TYPE_INT32
    return float(value), MAV_PARAM_TYPE_REAL32


def decode_value(pdef: ParamDef, wire_value: float, wire_type: int) -> float:
    """A PARAM_SET value back to a number.

    Integer parameters arrive bytewise (PX4's encoding, what MAVSDK sends a PX4 autopilot) or as a
    plain float (C cast, what some ground stations send): the bytewise reading is used when it is in
    range, else the float when that is a whole number in range.
    """
    if not pdef.is_int:
        return float(wire_value)
    candidates = []
    if wire_type in (1, 2, 3, 4, 5, 6):
        candidates.append(float(struct.unpack("<i", struct.pack("<f", wire_value))[0]))
    candidates.append(float(wire_value))
    for value in candidates:
        if math.isfinite(value) and value == round(value) and pdef.min_value <= value <= pdef.max_value:
            return value
    return candidates[0]


class ParamStore:
    """Named values with ranges; `set` validates. `fixed` gives read-only parameters their boot value."""

    def __init__(self, overrides: dict[str, float] | None = None, fixed: dict[str, float] | None = None):
        self._values = {p.name: p.default for p in PARAM_DEFS}
        for name, value in (fixed or {}).items():
            pdef = self.definition(name)
            if not pdef.read_only or not pdef.min_value <= float(value) <= pdef.max_value:
                raise ParamError(f"parameter {name}: cannot be fixed at {value}")
            self._values[name] = float(value)
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(PARAM_DEFS)

    def __getitem__(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def get(self, name: str) -> float:
        return self[name]

    def definition(self, name: str) -> ParamDef:
        try:
            return _BY_NAME[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    @staticmethod
    def index_of(name: str) -> int:
        return _INDEX[name]

    @staticmethod
    def name_at(index: int) -> str:
        if not 0 <= index < len(PARAM_DEFS):
            raise ParamError(f"parameter index {index} out of range 0..{len(PARAM_DEFS) - 1}")
        return PARAM_DEFS[index].name

    def names(self) -> list[str]:
        return [p.name for p in PARAM_DEFS]

    def set(self, name: str, value: float) -> float:
        """Set a parameter (validated); returns the value stored."""
        pdef = self.definition(name)
        if pdef.read_only:
            raise ParamError(f"parameter {name} is read-only (set at boot)")
        value = float(value)
        if math.isnan(value):
            raise ParamError(f"parameter {name}: NaN is not a value")
        if pdef.is_int:
            if value != round(value):
                raise ParamError(f"parameter {name}: integer expected, got {value}")
            if pdef.choices is not None and int(value) not in pdef.choices:
                raise ParamError(f"parameter {name}: {int(value)} is not one of {pdef.choices}")
        if not pdef.min_value <= value <= pdef.max_value:
            raise ParamError(f"parameter {name}: {value} outside [{pdef.min_value}, {pdef.max_value}]")
        self._values[name] = value
        return value
