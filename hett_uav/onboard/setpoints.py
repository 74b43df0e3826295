"""The setpoint streamer: a thread that resends the latest target at a fixed rate, whatever the policy does.

PX4 leaves Offboard when setpoints stop for COM_OF_LOSS_T (sim time), so the stream must never wait for
inference. `rate_hz` is in sim time: with a vehicle at speedup K the thread sends K * rate_hz per wall
second. Targets arrive in xy_map and are converted once, in `set_target`, through the safety limits and
the map <-> NED <-> WGS84 frames; the thread only resends a ready-made setpoint.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from hett_uav.citynav.geo import MapGeo, NedFrame, yaw_to_heading
from hett_uav.errors import HettError
from hett_uav.onboard.link import UNPACED_PACE, GlobalSetpoint, LocalNedSetpoint, Setpoint, Vehicle
from hett_uav.onboard.safety import SafetyLimits

MIN_RATE_HZ = 10.0
FRAMES = ("local_ned", "global_int")


@dataclass(frozen=True)
class Target:
    """A target in xy_map (absolute z) with a map yaw, and the setpoint it became."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    setpoint: Setpoint
    clamped: bool
    set_wall_s: float


class SetpointStreamer:
    """Resend the latest setpoint at `rate_hz` (sim time). `sent`, `send_times` record what went out."""

    def __init__(self, vehicle: Vehicle, limits: SafetyLimits, geo: MapGeo, origin_wgs84: tuple[float, float, float],
                 rate_hz: float = 20.0, frame: str = "local_ned", keep_times: int = 20000):
        if not rate_hz >= MIN_RATE_HZ:
            raise HettError(f"setpoint rate must be at least {MIN_RATE_HZ:g} Hz, got {rate_hz!r}")
        if frame not in FRAMES:
            raise HettError(f"setpoint frame must be one of {', '.join(FRAMES)}, got {frame!r}")
        self.vehicle = vehicle
        self.limits = limits
        self.geo = geo
        self.ned = NedFrame(*origin_wgs84)  # the vehicle's LOCAL_NED origin (Telemetry.origin_wgs84)
        self.rate_hz = float(rate_hz)
        self.frame = frame
        self.period_wall_s = 1.0 / (self.rate_hz * min(vehicle.speedup, UNPACED_PACE))
        self._lock = threading.Lock()
        self._target: Target | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.errors = 0
        self.send_times: list[float] = []
        self._keep_times = keep_times
        self.on_send = None  # optional callback(Target) after each send (the bench hooks in here)
        #: optional callable run before each send: "send" (the target), "skip", "stop" (end the stream at
        #: once) or a Setpoint to send instead (a hold position).
        self.guard: Callable[[], object] | None = None
        self.stopped_by_guard = False

    def make_setpoint(self, x_m: float, y_m: float, z_m: float, yaw_rad: float) -> tuple[Setpoint, tuple, bool]:
        """Clamp an xy_map target and express it in the streamer's frame."""
        cx, cy, cz, clamped = self.limits.clamp(x_m, y_m, z_m)
        if not math.isfinite(yaw_rad):
            yaw_rad = 0.0 if self._target is None else self._target.yaw_rad
        lat, lon, alt = self.geo.xy_to_wgs84(cx, cy, cz)
        heading = yaw_to_heading(yaw_rad)
        if self.frame == "global_int":
            sp: Setpoint = GlobalSetpoint(lat, lon, alt, heading)
        else:
            n, e, d = self.ned.wgs84_to_ned(lat, lon, alt)
            sp = LocalNedSetpoint(n, e, d, heading)
        return sp, (cx, cy, cz), clamped

    def set_target(self, x_m: float, y_m: float, z_m: float, yaw_rad: float) -> Target:
        sp, (cx, cy, cz), clamped = self.make_setpoint(x_m, y_m, z_m, yaw_rad)
        target = Target(cx, cy, cz, yaw_rad if math.isfinite(yaw_rad) else 0.0, sp, clamped, time.monotonic())
        with self._lock:
            self._target = target
        self._wake.set()  # a new target goes out now, not at the next tick
        return target

    @property
    def target(self) -> Target | None:
        with self._lock:
            return self._target

    def start(self) -> None:
        if self._target is None:
            raise HettError("set a target before starting the setpoint stream")
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="setpoints", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop sending at once (returns when the thread has sent its last setpoint)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def send_once(self) -> bool:
        """Ask the guard and send one setpoint now (the thread's body; lockstep calls it per sim step).

        False when the guard ended the stream."""
        if self.stopped_by_guard:
            return False
        with self._lock:
            target = self._target
        action = self.guard() if self.guard is not None else "send"
        if action == "stop":
            self.stopped_by_guard = True
            return False
        setpoint = target.setpoint if action == "send" else action
        if action != "skip":
            try:
                self.vehicle.send_setpoint(setpoint)
                self.sent += 1
                if len(self.send_times) < self._keep_times:
                    self.send_times.append(time.monotonic())
                if self.on_send is not None:
                    self.on_send(target)
            except OSError:
                self.errors += 1
        return True

    def _warm_geo(self) -> None:
        """Build this thread's map and LOCAL_NED transforms now, before the first send: pyproj builds them
        per thread on first use (0.1 s each on an idle machine, more under load), and the guard's first
        hold position (stale telemetry) would otherwise stall the stream by that much, inviting the
        vehicle's offboard-loss failsafe."""
        with self._lock:
            target = self._target
        lat, lon, alt = self.geo.xy_to_wgs84(target.x_m, target.y_m, target.z_m)
        self.geo.wgs84_to_xy(lat, lon, alt)
        self.ned.ned_to_wgs84(*self.ned.wgs84_to_ned(lat, lon, alt))

    def _run(self) -> None:
        self._warm_geo()
        next_t = time.monotonic()
        self._wake.clear()
        while not self._stop.is_set():
            if not self.send_once():
                return
            next_t += self.period_wall_s
            delay = next_t - time.monotonic()
            if delay < -5 * self.period_wall_s:
                next_t = time.monotonic()  # fell far behind (a stall): do not burst to catch up
                delay = 0.0
            if delay > 0 and self._wake.wait(delay):
                self._wake.clear()
                next_t = time.monotonic()
