"""The onboard agent's flight loop: ready -> arm -> take off to ground + 50 m -> Offboard -> decide/step ->
hold or land.

Each policy decision becomes one setpoint step (the policy's commanded target, at most 50 m away, clamped
by the safety limits); the streamer thread resends it while the vehicle flies; a frame is taken once the
vehicle has reached the step, and only a fresh frame is decided on. Before every setpoint the streamer
asks `_guard`: stale telemetry -> hold the last fresh position; the vehicle out of Offboard (or disarmed)
when the agent did not ask for it -> the operator (or a failsafe) has taken over: stop sending at once.

Time: waits are in sim seconds, measured as wall seconds * vehicle.speedup (see link.py).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from hett_uav.citynav.geo import MapGeo, heading_to_yaw, wrap_pi
from hett_uav.errors import HettError
from hett_uav.onboard.link import PX4_HOLD, PX4_OFFBOARD, PX4_TAKEOFF, LinkError, Setpoint, Telemetry, Vehicle, mode_name
from hett_uav.onboard.logs import FlightLogs
from hett_uav.onboard.safety import FIXED_AGL_M, SafetyLimits, check_simulator
from hett_uav.onboard.setpoints import SetpointStreamer

SEV_NOTICE, SEV_WARNING, SEV_INFO = 5, 4, 6


class FlightError(HettError):
    """The flight could not start or continue (vehicle refused, took too long, lost)."""


@dataclass
class AgentConfig:
    """Flight-loop settings; durations are sim seconds unless named _wall_s."""

    agl_m: float = FIXED_AGL_M
    on_arrival: str = "hold"  # "hold" or "land"
    allow_real_vehicle: bool = False
    setpoint_rate_hz: float = 20.0
    setpoint_frame: str = "local_ned"
    accept_radius_m: float = 2.0
    accept_alt_m: float = 2.0
    accept_yaw_rad: float = math.radians(10.0)
    cruise_speed_m_s: float = 5.0
    step_timeout_margin_s: float = 30.0
    offboard_warmup_s: float = 1.2
    takeoff_timeout_s: float = 120.0
    ready_timeout_wall_s: float = 60.0
    frame_timeout_wall_s: float = 5.0
    max_frame_age_s: float = 1.0
    max_frame_attempts: int = 10
    stale_give_up_s: float = 30.0
    on_link_loss: str = "hold"  # after stale_give_up_s of stale telemetry: "hold" or "land"
    max_decisions: int = 60
    track_period_s: float = 0.5
    policy_name: str = "HETT"

    def __post_init__(self):
        if self.on_arrival not in ("hold", "land"):
            raise HettError(f"on_arrival must be 'hold' or 'land', got {self.on_arrival!r}")
        if self.on_link_loss not in ("hold", "land"):
            raise HettError(f"on_link_loss must be 'hold' or 'land', got {self.on_link_loss!r}")


@dataclass
class FlightResult:
    """What happened: `outcome` is arrived | operator_takeover | telemetry_lost | camera_lost | step_limit."""

    outcome: str
    detail: str = ""
    steps: int = 0
    final_xy_map: tuple[float, float, float] | None = None
    final_wgs84: tuple[float, float, float] | None = None
    path_length_m: float = 0.0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    track_xy: list[tuple[float, float]] = field(default_factory=list)
    decisions: list[dict] = field(default_factory=list)
    start_xy_map: tuple[float, float] | None = None
    vehicle_class: str = ""
    holds: int = 0
    goal_xy_map: tuple[float, float] | None = None  # the policy's last goal estimate
    goal_distance_m: float | None = None  # from the final position to that goal


class Agent:
    """Flies `vehicle` with `policy` over one map. `camera.capture(timeout_s)` returns frames with .rgb,
    .depth_m and .capture_time_s (sim time); `print_fn` gets the live per-decision lines."""

    def __init__(self, vehicle: Vehicle, camera: Any, policy: Any, geo: MapGeo, limits: SafetyLimits,
                 ground_level_m: float, logs: FlightLogs | None = None, config: AgentConfig | None = None,
                 print_fn: Callable[[str], None] = print):
        self.vehicle, self.camera, self.policy, self.geo = vehicle, camera, policy, geo
        self.limits, self.ground_level_m, self.logs = limits, ground_level_m, logs
        self.cfg = config or AgentConfig()
        self.print = print_fn
        self.streamer: SetpointStreamer | None = None
        self._offboard_confirmed = False
        self._leaving_offboard = False
        self._takeover: str | None = None
        self._stale: str | None = None
        self._hold_setpoint: Setpoint | None = None
        self._last_fresh: Telemetry | None = None
        self._track: list[tuple[float, float]] = []
        self._track_t = -math.inf
        self._holds = 0
        self._stage: str | None = None
        self.result: FlightResult | None = None
        self.armed_once = False  # the agent has sent arm: from here on the logs are a flight's

    @property
    def goal_xy_map(self) -> tuple[float, float] | None:
        """The policy's latest goal estimate (None before its first decision)."""
        decisions = getattr(self, "_decisions", None)
        if not decisions:
            return None
        goal = tuple(decisions[-1]["goal_xy_map"])
        return goal if all(map(math.isfinite, goal)) else None

    # --- helpers --------------------------------------------------------------------------------
    def _sim_sleep(self, sim_s: float) -> None:
        time.sleep(max(0.0, sim_s / self.vehicle.speedup))

    def _event(self, text: str, severity: int = SEV_INFO, statustext: bool = True, **fields) -> None:
        self.print(f"[agent] {text}")
        if self.logs is not None:
            self.logs.decisions.record("event", text=text, **fields)
        if statustext:
            try:
                self.vehicle.statustext(f"{self.cfg.policy_name}: {text}"[:50], severity)
            except OSError:
                pass

    def pose_of(self, t: Telemetry) -> tuple[float, float, float, float]:
        """(x, y, z, yaw_rad) in xy_map from WGS84 telemetry."""
        x, y, z = self.geo.wgs84_to_xy(t.lat_deg, t.lon_deg, t.alt_amsl_m)
        yaw = heading_to_yaw(t.heading_rad) if math.isfinite(t.heading_rad) else 0.0
        return x, y, z, yaw

    def _note_track(self, t: Telemetry) -> None:
        if not math.isfinite(t.vehicle_time_s) or t.vehicle_time_s - self._track_t >= self.cfg.track_period_s:
            self._track_t = t.vehicle_time_s if math.isfinite(t.vehicle_time_s) else self._track_t
            x, y, _, _ = self.pose_of(t)
            self._track.append((x, y))

    # --- the guard the streamer runs before every setpoint -----------------------------------------
    def _guard(self):
        t = self.vehicle.telemetry()
        problem = self.limits.telemetry_problem(t)
        if problem is not None:
            if self._stale is None:
                self._stale = problem
                self._holds += 1
                if self._last_fresh is not None and self.streamer is not None:
                    x, y, z, yaw = self.pose_of(self._last_fresh)
                    self._hold_setpoint = self.streamer.make_setpoint(x, y, z, yaw)[0]
            return self._hold_setpoint or "skip"
        self._stale = None
        self._last_fresh = t
        if self._offboard_confirmed and not self._leaving_offboard:
            if t.custom_mode != PX4_OFFBOARD:
                self._takeover = f"vehicle switched to {mode_name(t.custom_mode)}"
                return "stop"
            if not t.armed:
                self._takeover = "vehicle disarmed"
                return "stop"
        return "send"

    # --- phases ---------------------------------------------------------------------------------
    def _wait(self, cond: Callable[[Telemetry], bool], timeout_s: float, what: str, poll_wall_s: float = 0.01,
              watch_takeover: bool = False) -> Telemetry | None:
        """Poll telemetry until `cond`; holds (stale) do not count towards the timeout beyond stale_give_up_s.
        Returns None if a takeover happened while waiting (with watch_takeover)."""
        start = time.monotonic()
        stale_since = None
        while True:
            if watch_takeover and self._takeover is not None:
                return None
            t = self.vehicle.telemetry()
            problem = self.limits.telemetry_problem(t)
            now = time.monotonic()
            if problem is None:
                if stale_since is not None:
                    start += now - stale_since
                    self._event("telemetry fresh again, resuming", SEV_NOTICE)
                    stale_since = None
                self._note_track(t)
                if cond(t):
                    return t
            else:
                if stale_since is None:
                    stale_since = now
                    self._event(f"holding: {problem}", SEV_WARNING)
                elif (now - stale_since) * self.vehicle.speedup > self.cfg.stale_give_up_s:
                    raise _Lost("telemetry_lost", f"{problem} for over {self.cfg.stale_give_up_s:g} s")
            if stale_since is None and (now - start) * self.vehicle.speedup > timeout_s:
                raise FlightError(f"timed out after {timeout_s:g} s waiting for {what}")
            time.sleep(poll_wall_s)

    def preflight(self) -> Telemetry:
        t = self.vehicle.wait_ready(self.cfg.ready_timeout_wall_s)
        self.vehicle_class = check_simulator(self.vehicle, self.cfg.allow_real_vehicle)
        self._event(f"vehicle is a {self.vehicle_class}", statustext=False)
        if t.armed:
            raise FlightError("the vehicle is already armed: the agent only starts from the ground, disarmed")
        return t

    def takeoff(self, t: Telemetry) -> Telemetry:
        x, y, z, yaw = self.pose_of(t)
        target_z = self.ground_level_m + self.cfg.agl_m
        climb_m = target_z - z  # MIS_TAKEOFF_ALT is above home, and PX4 sets home where it arms: here
        if not self.limits.z_min <= target_z <= self.limits.z_max or climb_m <= 0:
            raise FlightError(f"takeoff altitude z={target_z:.1f} m is outside the altitude band "
                              f"[{self.limits.z_min:.1f}, {self.limits.z_max:.1f}] or below home")
        if not self.limits.contains(x, y, target_z):
            raise FlightError(f"the vehicle at ({x:.1f}, {y:.1f}) is outside the map bounds")
        self.vehicle.set_param("MIS_TAKEOFF_ALT", climb_m)
        self._event(f"arming; takeoff to {self.cfg.agl_m:g} m AGL")
        self.armed_once = True
        self.vehicle.arm()
        self.vehicle.takeoff()
        seen_takeoff = False

        def climbed(s: Telemetry) -> bool:
            nonlocal seen_takeoff
            seen_takeoff = seen_takeoff or s.custom_mode == PX4_TAKEOFF
            if seen_takeoff:
                self._check_not_taken_over(s, "during takeoff")
            return abs(self.pose_of(s)[2] - target_z) < 1.0

        return self._wait(climbed, self.cfg.takeoff_timeout_s, f"the climb to z={target_z:.1f} m")

    def _check_not_taken_over(self, t: Telemetry, when: str) -> None:
        """Before Offboard the vehicle flies TAKEOFF, then holds; any other mode, or a disarm, is an
        operator (or a failsafe) taking over: the agent must not take the vehicle back."""
        if not t.armed:
            raise _Takeover(f"vehicle disarmed {when}")
        if t.custom_mode not in (PX4_TAKEOFF, PX4_HOLD):
            raise _Takeover(f"vehicle switched to {mode_name(t.custom_mode)} {when}")

    def start_offboard(self, t: Telemetry) -> None:
        x, y, z, yaw = self.pose_of(t)
        self.streamer = SetpointStreamer(self.vehicle, self.limits, self.geo, self._local_origin(t),
                                         self.cfg.setpoint_rate_hz, self.cfg.setpoint_frame)
        self.streamer.guard = self._guard
        self.streamer.set_target(x, y, self.ground_level_m + self.cfg.agl_m, yaw)
        self.streamer.start()
        need = int(math.ceil(self.cfg.offboard_warmup_s * self.cfg.setpoint_rate_hz))
        self._sim_sleep(self.cfg.offboard_warmup_s)
        deadline = time.monotonic() + 5.0
        while self.streamer.sent < need and time.monotonic() < deadline:
            time.sleep(0.002)
        self._check_not_taken_over(self.vehicle.telemetry(), "before offboard")
        for attempt in range(3):
            try:
                self.vehicle.set_mode(PX4_OFFBOARD)
                break
            except LinkError:
                if attempt == 2:
                    raise
                self._sim_sleep(self.cfg.offboard_warmup_s)
        self._wait(lambda s: s.custom_mode == PX4_OFFBOARD, 5.0, "the vehicle to report OFFBOARD")
        self._offboard_confirmed = True
        self._event("offboard: agent in control")

    def _local_origin(self, t: Telemetry) -> tuple[float, float, float]:
        """The estimator's LOCAL_NED origin, which LOCAL_NED setpoints are relative to (not home: PX4
        moves home at every arm and keeps the origin for the whole boot)."""
        if not t.has_origin:
            raise FlightError("the vehicle reports no estimator origin (GPS_GLOBAL_ORIGIN, or HOME_POSITION "
                              "x/y/z): LOCAL_NED setpoints would have no frame")
        if self.logs is not None:
            self.logs.decisions.record("event", text="local origin", origin_wgs84=list(t.origin_wgs84),
                                       source=t.origin_source,
                                       home_ned=[t.home_north_m, t.home_east_m, t.home_down_m])
        return t.origin_wgs84

    def _capture(self, not_before_s: float):
        """A frame captured after `not_before_s` (vehicle time) and fresh; None after too many failures."""
        for attempt in range(self.cfg.max_frame_attempts):
            if self._takeover is not None:
                return None
            sent = time.monotonic()
            try:
                frame = self.camera.capture(self.cfg.frame_timeout_wall_s)
            except (OSError, TimeoutError, HettError) as exc:
                self._event(f"holding: camera {type(exc).__name__}: {exc}"[:120], SEV_WARNING)
                self._sim_sleep(0.5)
                continue
            round_trip_s = (time.monotonic() - sent) * self.vehicle.speedup
            cap = float(getattr(frame, "capture_time_s", math.nan))
            vt = self.vehicle.telemetry().vehicle_time_s
            age = vt - cap if math.isfinite(vt) and math.isfinite(cap) else round_trip_s
            if round_trip_s > self.cfg.max_frame_age_s or age > self.cfg.max_frame_age_s + 0.5 or (
                    math.isfinite(cap) and math.isfinite(not_before_s) and cap < not_before_s - 0.25):
                self._event(f"holding: stale frame (age {max(age, round_trip_s):.2f} s), retaking", SEV_WARNING)
                continue
            return frame
        return None

    def _reached(self, t: Telemetry, tx: float, ty: float, tz: float, tyaw: float) -> bool:
        x, y, z, yaw = self.pose_of(t)
        return (math.hypot(tx - x, ty - y) <= self.cfg.accept_radius_m and abs(tz - z) <= self.cfg.accept_alt_m
                and abs(wrap_pi(tyaw - yaw)) <= self.cfg.accept_yaw_rad)

    def navigate(self, instruction: str, landmark_polygons: list, nav_frame: Any) -> str:
        self.policy.reset(instruction, landmark_polygons, frame=nav_frame)
        reached_at = -math.inf
        for step in range(self.cfg.max_decisions):
            if self._takeover is not None:
                return "operator_takeover"
            frame = self._capture(reached_at)
            if frame is None:
                if self._takeover is not None:
                    return "operator_takeover"
                raise _Lost("camera_lost", f"no fresh camera frame after {self.cfg.max_frame_attempts} tries")
            t = self._fresh_telemetry_or_wait()
            pose = self.pose_of(t)
            t0 = time.monotonic()
            d = self.policy.step(frame, pose)
            think_s = time.monotonic() - t0
            if self._takeover is not None:
                return "operator_takeover"
            tx, ty = (float(v) for v in d.target_xy_map)
            tz = self.ground_level_m + self.cfg.agl_m
            tyaw = float(d.target_yaw_rad)
            # the step is the policy's commanded move, capped at 50 m from the current pose
            dx, dy = tx - pose[0], ty - pose[1]
            dist = math.hypot(dx, dy)
            if dist > 50.0:
                tx, ty = pose[0] + dx * 50.0 / dist, pose[1] + dy * 50.0 / dist
            target = None if d.stop else self.streamer.set_target(tx, ty, tz, tyaw)
            if target is not None:
                tx, ty, tz = target.x_m, target.y_m, target.z_m
            self._log_decision(step, d, pose, (tx, ty, tz, tyaw), target, think_s, frame)
            if d.stage != self._stage:
                self._stage = d.stage
                self._event(f"stage {d.stage} (step {step})", SEV_NOTICE)
            if d.stop:
                # a policy that stops because its own step budget ran out has not arrived
                return "step_limit" if getattr(d, "reason", "") == "max_steps" else "arrived"
            timeout = math.hypot(tx - pose[0], ty - pose[1]) / self.cfg.cruise_speed_m_s + self.cfg.step_timeout_margin_s
            try:
                got = self._wait(lambda s: self._reached(s, tx, ty, tz, tyaw), timeout, f"step {step}",
                                 watch_takeover=True)
            except FlightError:
                self._event(f"step {step} not reached in {timeout:.0f} s; deciding from here", SEV_WARNING)
                got = self.vehicle.telemetry()
            if got is None:
                return "operator_takeover"
            reached_at = got.vehicle_time_s
        return "step_limit"

    def _fresh_telemetry_or_wait(self) -> Telemetry:
        return self._wait(lambda s: True, self.cfg.stale_give_up_s, "fresh telemetry")

    def _log_decision(self, step, d, pose, target, sp_target, think_s, frame) -> None:
        tx, ty, tz, tyaw = target
        lat, lon, alt = self.geo.xy_to_wgs84(tx, ty, tz)
        gx, gy = (float(v) for v in d.goal_xy_map)
        dist = math.hypot(tx - pose[0], ty - pose[1])
        goal_dist = math.hypot(gx - pose[0], gy - pose[1])
        rec = dict(step=step, stage=d.stage, stop=bool(d.stop), reason=getattr(d, "reason", ""),
                   pose_xy_map=[pose[0], pose[1], pose[2]], yaw_rad=pose[3], goal_xy_map=[gx, gy],
                   goal_distance_m=goal_dist, target_xy_map=[tx, ty, tz], target_yaw_rad=tyaw,
                   target_wgs84=[lat, lon, alt], step_distance_m=dist, progress=float(d.progress),
                   clamped=bool(sp_target.clamped) if sp_target is not None else False, think_wall_s=think_s,
                   frame_capture_time_s=getattr(frame, "capture_time_s", None),
                   vehicle_time_s=self.vehicle.telemetry().vehicle_time_s)
        self._decisions.append(rec)
        if self.logs is not None:
            self.logs.decisions.record("decision", **rec)
        self.print(f"step {step:2d} {d.stage:6s} target ({tx:8.1f}, {ty:8.1f}) = ({lat:.6f}, {lon:.6f}) "
                   f"dist {dist:5.1f} m  goal {goal_dist:6.1f} m  progress {float(d.progress):.2f}"
                   + ("  [clamped]" if rec["clamped"] else ""))

    def arrive(self, outcome: str = "arrived") -> None:
        """Hold (or land) where the flight ended; the event says why it ended there."""
        self._leaving_offboard = True
        why = "arrived" if outcome == "arrived" else "step limit reached"
        if self.cfg.on_arrival == "land":
            self._event(f"{why}: landing")
            self.vehicle.land()
            self._wait(lambda s: not s.armed, 300.0, "landing and disarm")
        else:
            self._event(f"{why}: holding")
            self.vehicle.set_mode(PX4_HOLD)
            self._wait(lambda s: s.custom_mode == PX4_HOLD, 5.0, "the vehicle to report HOLD")

    def fly(self, instruction: str, landmark_polygons: list, nav_frame: Any) -> FlightResult:
        """Fly one instruction; returns the result (operator takeover and losses are results, not errors)."""
        wall0 = time.monotonic()
        self._decisions: list[dict] = []
        t = self.preflight()
        vt0 = t.vehicle_time_s
        start = self.pose_of(t)
        self._track.append((start[0], start[1]))
        outcome, detail = "arrived", ""
        try:
            t = self.takeoff(t)
            self.start_offboard(t)
            outcome = self.navigate(instruction, landmark_polygons, nav_frame)
            if outcome == "arrived" or outcome == "step_limit":
                self.arrive(outcome)
        except _Takeover as tk:
            outcome, self._takeover = "operator_takeover", tk.detail
        except _Lost as lost:
            outcome, detail = lost.outcome, lost.detail
            self._event(f"{outcome}: {detail}"[:120], SEV_WARNING)
            self._leaving_offboard = True
            land = outcome == "telemetry_lost" and self.cfg.on_link_loss == "land"
            try:
                self.vehicle.land() if land else self.vehicle.set_mode(PX4_HOLD)
            except LinkError as exc:  # the vehicle's own failsafe (COM_OBL_RC_ACT) takes over
                self._event(f"{'land' if land else 'hold'} command failed: {exc}", SEV_WARNING, statustext=False)
        except BaseException:
            # an error mid-flight (a refused command, a timeout, Ctrl-C): leave the vehicle holding
            if self.streamer is not None and self._takeover is None:
                self._leaving_offboard = True
                try:
                    self.vehicle.set_mode(PX4_HOLD)
                except (LinkError, OSError):
                    pass  # the vehicle's offboard-loss failsafe acts once the stream stops
            raise
        finally:
            if self.streamer is not None:
                self.streamer.stop()
        if outcome == "operator_takeover":
            detail = self._takeover or ""
            self._event(f"operator took control ({detail}); agent stopped commanding", SEV_WARNING)
        t = self.vehicle.telemetry()
        end = self.pose_of(t) if t.has_position else None
        if end is not None:
            self._track.append((end[0], end[1]))
        path = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(self._track, self._track[1:]))
        goal = tuple(self._decisions[-1]["goal_xy_map"]) if self._decisions else None
        goal_dist = None
        if goal is not None and end is not None and all(map(math.isfinite, goal)):
            goal_dist = math.hypot(goal[0] - end[0], goal[1] - end[1])
        self.result = FlightResult(
            outcome=outcome, detail=detail, steps=len(self._decisions),
            final_xy_map=tuple(end[:3]) if end else None,
            final_wgs84=(t.lat_deg, t.lon_deg, t.alt_amsl_m) if end else None, path_length_m=path,
            sim_time_s=(t.vehicle_time_s - vt0) if math.isfinite(vt0) else math.nan,
            wall_time_s=time.monotonic() - wall0, track_xy=list(self._track), decisions=list(self._decisions),
            start_xy_map=(start[0], start[1]), vehicle_class=self.vehicle_class, holds=self._holds,
            goal_xy_map=goal, goal_distance_m=goal_dist)
        return self.result


class _Takeover(Exception):
    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class _Lost(Exception):
    def __init__(self, outcome: str, detail: str):
        super().__init__(detail)
        self.outcome, self.detail = outcome, detail
