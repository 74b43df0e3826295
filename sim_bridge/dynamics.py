"""Multicopter point-mass: a position/velocity controller with speed, acceleration and yaw-rate limits.

State lives in xy_map (x east, y north, z absolute elevation, velocities east/north/up). The controller
steers on the *estimated* position (true position plus seeded GPS noise), as an autopilot does; wind
pushes the true position. Ground is the map's ground level (CityNav has no collisions with buildings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hett_uav.citynav.geo import wrap_pi

GRAVITY_M_S2 = 9.80665
POS_GAIN_1_S = 1.0
YAW_GAIN_1_S = 2.0
LANDED_EPS_M = 0.05


@dataclass
class VehicleState:
    """True state in xy_map."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    ve_m_s: float = 0.0
    vn_m_s: float = 0.0
    vu_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    ae_m_s2: float = 0.0
    an_m_s2: float = 0.0
    on_ground: bool = True


@dataclass
class Limits:
    """Speed, acceleration and yaw-rate limits for one step (from parameters and the active mode)."""

    speed_xy_m_s: float
    speed_up_m_s: float
    speed_down_m_s: float
    acc_xy_m_s2: float
    acc_z_m_s2: float
    yaw_rate_rad_s: float


@dataclass
class Setpoint:
    """What the controller tracks. None = not commanded on that axis (velocity held at 0 there)."""

    x_m: float | None = None
    y_m: float | None = None
    z_m: float | None = None
    ve_m_s: float | None = None
    vn_m_s: float | None = None
    vu_m_s: float | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    speed_xy_m_s: float | None = None  # a tighter horizontal limit (cruise speed in auto modes)

    def is_finite(self) -> bool:
        """No NaN/Inf on any commanded axis (None = not commanded is fine)."""
        return all(v is None or math.isfinite(v) for v in (
            self.x_m, self.y_m, self.z_m, self.ve_m_s, self.vn_m_s, self.vu_m_s, self.yaw_rad, self.yaw_rate_rad_s,
            self.speed_xy_m_s))


def _approach_speed(dist_m: float, v_max: float, acc: float) -> float:
    """Speed towards a target that can still stop there: min(v_max, k*d, sqrt(2*a*d))."""
    return min(v_max, POS_GAIN_1_S * dist_m, math.sqrt(2.0 * acc * max(dist_m, 0.0)))


@dataclass
class Disturbances:
    """Seeded wind gusts and GPS error (first-order Gauss-Markov processes)."""

    rng: np.random.Generator
    wind_e_m_s: float = 0.0
    wind_n_m_s: float = 0.0
    gust: np.ndarray = field(default_factory=lambda: np.zeros(2))
    gps_err: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def step(self, dt_s: float, wind_speed_m_s: float, wind_dir_deg: float, gps_sigma_m: float) -> None:
        heading = math.radians(wind_dir_deg)
        if wind_speed_m_s > 0.0:
            a = math.exp(-dt_s / 3.0)
            self.gust = a * self.gust + math.sqrt(1 - a * a) * 0.3 * wind_speed_m_s * self.rng.standard_normal(2)
        else:
            self.gust[:] = 0.0
        self.wind_e_m_s = wind_speed_m_s * math.sin(heading) + float(self.gust[0])
        self.wind_n_m_s = wind_speed_m_s * math.cos(heading) + float(self.gust[1])
        if gps_sigma_m > 0.0:
            a = math.exp(-dt_s / 5.0)
            self.gps_err = a * self.gps_err + math.sqrt(1 - a * a) * gps_sigma_m * self.rng.standard_normal(3)
        else:
            self.gps_err[:] = 0.0


class PointMass:
    """Steps a VehicleState towards a Setpoint under Limits."""

    def __init__(self, ground_level_m: float):
        self.ground_level_m = ground_level_m

    def step(self, s: VehicleState, sp: Setpoint | None, lim: Limits, dt_s: float, armed: bool,
             dist: Disturbances | None = None) -> None:
        err = [float(e) for e in dist.gps_err] if dist is not None else (0.0, 0.0, 0.0)
        ex, ey, ez = s.x_m + err[0], s.y_m + err[1], s.z_m + err[2]
        v_max = lim.speed_xy_m_s if sp is None or sp.speed_xy_m_s is None else min(lim.speed_xy_m_s, sp.speed_xy_m_s)
        flying = armed and not (s.on_ground and (sp is None or not self._wants_up(sp, ez)))
        if not flying:
            self._rest_on_ground(s, sp, lim, dt_s, armed)
            return
        # horizontal
        de = dn = 0.0
        if sp is not None and sp.x_m is not None and sp.y_m is not None:
            dx, dy = sp.x_m - ex, sp.y_m - ey
            d = math.hypot(dx, dy)
            spd = _approach_speed(d, v_max, lim.acc_xy_m_s2)
            if d > 1e-6:
                de, dn = dx / d * spd, dy / d * spd
            de += sp.ve_m_s or 0.0
            dn += sp.vn_m_s or 0.0
        elif sp is not None:
            de, dn = sp.ve_m_s or 0.0, sp.vn_m_s or 0.0
        mag = math.hypot(de, dn)
        if mag > v_max:
            de, dn = de / mag * v_max, dn / mag * v_max
        ae, an = (de - s.ve_m_s) / dt_s, (dn - s.vn_m_s) / dt_s
        amag = math.hypot(ae, an)
        if amag > lim.acc_xy_m_s2:
            ae, an = ae / amag * lim.acc_xy_m_s2, an / amag * lim.acc_xy_m_s2
        s.ve_m_s += ae * dt_s
        s.vn_m_s += an * dt_s
        s.ae_m_s2, s.an_m_s2 = ae, an
        # vertical
        du = 0.0
        if sp is not None and sp.z_m is not None:
            dz = sp.z_m - ez
            cap = lim.speed_up_m_s if dz > 0 else lim.speed_down_m_s
            du = math.copysign(_approach_speed(abs(dz), cap, lim.acc_z_m_s2), dz) + (sp.vu_m_s or 0.0)
        elif sp is not None and sp.vu_m_s is not None:
            du = sp.vu_m_s
        du = min(max(du, -lim.speed_down_m_s), lim.speed_up_m_s)
        au = min(max((du - s.vu_m_s) / dt_s, -lim.acc_z_m_s2), lim.acc_z_m_s2)
        s.vu_m_s += au * dt_s
        # yaw
        if sp is not None and sp.yaw_rad is not None:
            rate = YAW_GAIN_1_S * wrap_pi(sp.yaw_rad - s.yaw_rad)
        elif sp is not None and sp.yaw_rate_rad_s is not None:
            rate = sp.yaw_rate_rad_s
        else:
            rate = 0.0
        s.yaw_rate_rad_s = min(max(rate, -lim.yaw_rate_rad_s), lim.yaw_rate_rad_s)
        s.yaw_rad = wrap_pi(s.yaw_rad + s.yaw_rate_rad_s * dt_s)
        # integrate (wind acts on the true position; the position loop corrects it)
        we, wn = (dist.wind_e_m_s, dist.wind_n_m_s) if dist is not None else (0.0, 0.0)
        s.x_m += (s.ve_m_s + 0.3 * we) * dt_s
        s.y_m += (s.vn_m_s + 0.3 * wn) * dt_s
        s.z_m += s.vu_m_s * dt_s
        s.on_ground = False
        if s.z_m <= self.ground_level_m:
            s.z_m = self.ground_level_m
            s.vu_m_s = max(s.vu_m_s, 0.0)
            if s.vu_m_s <= 0.0:
                self._touch_down(s)

    def _wants_up(self, sp: Setpoint, ez: float) -> bool:
        if sp.z_m is not None:
            return sp.z_m > ez + LANDED_EPS_M
        return (sp.vu_m_s or 0.0) > 0.0

    def _touch_down(self, s: VehicleState) -> None:
        s.on_ground = True
        s.ve_m_s = s.vn_m_s = s.vu_m_s = 0.0
        s.ae_m_s2 = s.an_m_s2 = 0.0
        s.yaw_rate_rad_s = 0.0

    def _rest_on_ground(self, s: VehicleState, sp: Setpoint | None, lim: Limits, dt_s: float, armed: bool) -> None:
        """Landed (or disarmed): no motion; an armed vehicle may still turn on the spot."""
        if s.z_m > self.ground_level_m + LANDED_EPS_M and not armed:
            # disarmed in the air: falls
            s.vu_m_s = max(s.vu_m_s - GRAVITY_M_S2 * dt_s, -30.0)
            s.z_m = max(s.z_m + s.vu_m_s * dt_s, self.ground_level_m)
            s.on_ground = s.z_m <= self.ground_level_m
            if s.on_ground:
                self._touch_down(s)
            return
        s.z_m = max(s.z_m, self.ground_level_m)
        self._touch_down(s)
        if armed and sp is not None and sp.yaw_rad is not None:
            rate = min(max(YAW_GAIN_1_S * wrap_pi(sp.yaw_rad - s.yaw_rad), -lim.yaw_rate_rad_s), lim.yaw_rate_rad_s)
            s.yaw_rad = wrap_pi(s.yaw_rad + rate * dt_s)


def attitude_from_accel(ae: float, an: float, heading_rad: float) -> tuple[float, float]:
    """(roll_rad, pitch_rad) a multicopter needs for a horizontal acceleration (NED body convention)."""
    fwd = an * math.cos(heading_rad) + ae * math.sin(heading_rad)
    right = -an * math.sin(heading_rad) + ae * math.cos(heading_rad)
    return math.atan2(right, GRAVITY_M_S2), -math.atan2(fwd, GRAVITY_M_S2)


@dataclass
class Battery:
    """A 4S pack that drains linearly over SIM_BAT_FLIGHT_S while armed."""

    remaining: float = 1.0
    cells: int = 4
    capacity_mah: float = 5000.0

    def step(self, dt_s: float, armed: bool, flight_s: float) -> None:
        if armed:
            self.remaining = max(0.0, self.remaining - dt_s / flight_s)

    def voltage_v(self, armed: bool) -> float:
        sag = 0.3 if armed else 0.0
        return self.cells * (3.5 + 0.7 * self.remaining) - sag

    def current_a(self, armed: bool) -> float:
        return 15.0 if armed else 0.5

    def consumed_mah(self) -> float:
        return (1.0 - self.remaining) * self.capacity_mah
