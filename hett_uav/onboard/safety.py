"""Safety checks that fail closed: the geofence and altitude band every setpoint passes through, telemetry
freshness, and the refusal to arm a vehicle that is not a simulator.

* Every target is clamped into the map bounds (shrunk by `margin_m`) and the altitude band before it
  becomes a setpoint; a non-finite target is refused (SafetyError), never sent.
* Telemetry whose position is older than `max_telemetry_age_s` sim seconds (1 s), or a heartbeat older
  than 3 s, means hold: the agent stops deciding and the streamer holds position.
* Simulator detection: the vehicle must answer a PARAM_REQUEST_READ for a parameter only simulators have
  (`SIM_GF_MAP` of sim_bridge, `SIM_BAT_DRAIN` of PX4 SITL, `SIM_SPEEDUP` of ArduPilot SITL). A vehicle
  that answers none of them is treated as real and is not armed unless `--allow-real-vehicle` is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hett_uav.errors import HettError
from hett_uav.onboard.link import Telemetry, Vehicle

FIXED_AGL_M = 50.0


class SafetyError(HettError):
    """A target, vehicle or telemetry state the agent refuses to act on."""


class RealVehicleError(SafetyError):
    """The vehicle does not look like a simulator and --allow-real-vehicle was not given."""


@dataclass(frozen=True)
class SafetyLimits:
    """Where setpoints may go: xy_map bounds and an altitude band (absolute z, metres)."""

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    z_min: float
    z_max: float
    margin_m: float = 5.0
    max_telemetry_age_s: float = 1.0
    max_heartbeat_age_s: float = 3.0

    @classmethod
    def for_map(cls, bounds, ground_level_m: float, agl_min_m: float = 20.0, agl_max_m: float = 80.0,
                margin_m: float = 5.0) -> SafetyLimits:
        """Limits for a map (`MapBounds`-like): the bounds, and ground + [agl_min_m, agl_max_m]."""
        return cls(bounds.x_min, bounds.y_min, bounds.x_max, bounds.y_max, ground_level_m + agl_min_m,
                   ground_level_m + agl_max_m, margin_m)

    def clamp(self, x_m: float, y_m: float, z_m: float) -> tuple[float, float, float, bool]:
        """The nearest allowed point to (x, y, z) and whether it had to move. Non-finite -> SafetyError."""
        if not all(math.isfinite(v) for v in (x_m, y_m, z_m)):
            raise SafetyError(f"refusing a non-finite target ({x_m}, {y_m}, {z_m})")
        lo_x, hi_x = self.x_min + self.margin_m, self.x_max - self.margin_m
        lo_y, hi_y = self.y_min + self.margin_m, self.y_max - self.margin_m
        if lo_x > hi_x or lo_y > hi_y:
            raise SafetyError("map bounds are smaller than twice the safety margin")
        cx, cy = min(max(x_m, lo_x), hi_x), min(max(y_m, lo_y), hi_y)
        cz = min(max(z_m, self.z_min), self.z_max)
        return cx, cy, cz, (cx, cy, cz) != (x_m, y_m, z_m)

    def contains(self, x_m: float, y_m: float, z_m: float) -> bool:
        return (self.x_min <= x_m <= self.x_max and self.y_min <= y_m <= self.y_max
                and self.z_min - 1e-6 <= z_m <= self.z_max + 1e-6)

    def telemetry_problem(self, t: Telemetry) -> str | None:
        """Why this telemetry must not be flown on (stale, missing), or None when it is fresh."""
        if not t.has_position:
            return "no position telemetry"
        if not t.position_age_s <= self.max_telemetry_age_s:
            return f"position telemetry is {t.position_age_s:.1f} s old (limit {self.max_telemetry_age_s:g} s)"
        if not t.heartbeat_age_s <= self.max_heartbeat_age_s:
            return f"no autopilot heartbeat for {t.heartbeat_age_s:.1f} s"
        return None


def check_simulator(vehicle: Vehicle, allow_real_vehicle: bool, timeout_s: float = 1.5) -> str:
    """Return how the vehicle was classified; raise RealVehicleError for a real one unless allowed."""
    evidence = vehicle.simulator_evidence(timeout_s)
    if evidence is not None:
        return f"simulator ({evidence})"
    if not allow_real_vehicle:
        raise RealVehicleError(
            "the vehicle answers none of the simulator parameters (SIM_GF_MAP, SIM_BAT_DRAIN, SIM_SPEEDUP): "
            "it may be a real aircraft; refusing to arm it (pass --allow-real-vehicle to fly it anyway)")
    return "real vehicle (allowed by --allow-real-vehicle)"
