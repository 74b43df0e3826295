"""The onboard agent's flight loop: ready -> arm -> take off to ground + 50 m -> Offboard -> decide/step ->
hold or land.

Each policy decision becomes one setpoint step (the policy's commanded target, at most 50 m away, clamped
by the safety limits); the streamer thread resends it while the vehicle flies; a frame is taken once the
vehicle has reached the step, and only a fresh frame is decided on. Before every setpoint the streamer
asks `_guard`: stale telemetry -> hold the last fresh position; the vehicle out of Offboard (or disarmed)
when the agent did not ask for it -> the operator (or a failsafe) has taken over: stop sending at once.

Time: waits are in sim seconds: wall seconds * vehicle.speedup for a paced vehicle, the vehicle's own
clock for an unpaced one (see link.py). Waits wake on the telemetry they wait for (`wait_update`).

Lockstep (a `LockstepClient`, hett_uav.onboard.lockstep): the agent owns the vehicle's clock. Sim time
runs only inside waits, `lockstep_period_s` at a time: the agent sends the current setpoint, lets the
vehicle run one period and stop, and reads everything it sent up to there (`sync_through`) before it
checks the wait's condition again. Frames are taken, decisions made and commands sent while the vehicle
stands still, so the flight is the same at any speedup and any load (docs/onboard.md). Setpoints go
out once per period of sim time, from the waits; the setpoint thread only keeps the stream alive
(10 Hz of wall time) for when the vehicle frees its clock because the agent stalled.
"""

from __future__ import annotations

import contextlib
import enum
import functools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any

from hett_uav.citynav.geo import MapGeo, heading_to_yaw, wrap_pi
from hett_uav.errors import HettError
from hett_uav.onboard.link import (
    PX4_HOLD,
    PX4_OFFBOARD,
    PX4_TAKEOFF,
    LinkError,
    Setpoint,
    Telemetry,
    Vehicle,
    mode_name,
)
from hett_uav.onboard.lockstep import LockstepError
from hett_uav.onboard.logs import FlightLogs
from hett_uav.onboard.safety import FIXED_AGL_M, SafetyLimits, check_simulator
from hett_uav.onboard.setpoints import SetpointStreamer
from hett_uav.onboard.supervise import Abort, Supervisor

SEV_NOTICE, SEV_WARNING, SEV_INFO = 5, 4, 6
#: Lockstep: wall seconds between the setpoint thread's keep-alive setpoints (the waits send the real
#: stream, one per lockstep period of sim time); under sim_bridge's SIM_OF_LOSS_WALL (0.3 s).
LOCKSTEP_KEEPALIVE_WALL_S = 0.1
#: wall seconds an abort waits for the Hold command's ACK (the whole abort must end within 2 s)
HOLD_BUDGET_WALL_S = 1.0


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
    prearm_frame_attempts: int = 3
    require_landmarks: bool = False  # pre-arm: the instruction must be grounded on a landmark (fly: on)
    stale_give_up_s: float = 30.0
    on_link_loss: str = "hold"  # after stale_give_up_s of stale telemetry: "hold" or "land"
    max_decisions: int = 60
    track_period_s: float = 0.5
    policy_name: str = "HETT"
    #: lockstep: sim seconds the vehicle runs per request; a setpoint goes out with each (>= 2 Hz for PX4)
    lockstep_period_s: float = 0.1
    #: the vehicle must announce its speedup (SIM_SPEEDUP): true for the simulator fly starts itself
    require_announced_speedup: bool = False

    def __post_init__(self):
        if self.on_arrival not in ("hold", "land"):
            raise HettError(f"on_arrival must be 'hold' or 'land', got {self.on_arrival!r}")
        if not 0.02 <= self.lockstep_period_s <= 0.4:
            raise HettError(f"lockstep_period_s must be in [0.02, 0.4] s, got {self.lockstep_period_s!r}")
        if self.on_link_loss not in ("hold", "land"):
            raise HettError(f"on_link_loss must be 'hold' or 'land', got {self.on_link_loss!r}")


@dataclass
class FlightResult:
    """What happened: `outcome` is one of hett_uav/onboard/outcomes.py (arrived, step_limit, ...)."""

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


class Phase(enum.Enum):
    """Where the agent's flight is; `Agent.phase` holds one, and `_enter` allows only the moves in
    `_NEXT` (a flight goes down this list, skipping ahead only where `_NEXT` says)."""

    GROUND = "ground"  # preflight and pre-arm checks: nothing sent that moves the vehicle
    CLIMBING = "climbing"  # arm and takeoff sent
    STREAMING = "streaming"  # the setpoint stream is on; Offboard asked for, not yet reported
    OFFBOARD = "offboard"  # the vehicle reported Offboard: the agent flies it, a mode change is a takeover
    LEAVING = "leaving"  # the agent itself ends the flight (hold, land, abort): mode changes are its own
    ENDED = "ended"  # the stream has stopped


_NEXT = {
    Phase.GROUND: {Phase.CLIMBING, Phase.ENDED},
    Phase.CLIMBING: {Phase.STREAMING, Phase.LEAVING, Phase.ENDED},
    Phase.STREAMING: {Phase.OFFBOARD, Phase.LEAVING, Phase.ENDED},
    Phase.OFFBOARD: {Phase.LEAVING, Phase.ENDED},
    Phase.LEAVING: {Phase.ENDED},
    Phase.ENDED: set(),
}


class Agent:
    """Flies `vehicle` with `policy` over one map. `camera.capture(timeout_s)` returns frames with .rgb,
    .depth_m and .capture_time_s (sim time); `print_fn` gets the live per-decision lines."""

    def __init__(self, vehicle: Vehicle, camera: Any, policy: Any, geo: MapGeo, limits: SafetyLimits,
                 ground_level_m: float, logs: FlightLogs | None = None, config: AgentConfig | None = None,
                 print_fn: Callable[[str], None] = print, lockstep: Any = None,
                 supervisor: Supervisor | None = None):
        self.vehicle, self.camera, self.policy, self.geo = vehicle, camera, policy, geo
        self.supervisor = supervisor
        #: a LockstepClient: the agent then advances the vehicle's clock itself (None: it runs free)
        self.lockstep = lockstep
        self._vehicle_clock = bool(getattr(vehicle, "vehicle_clock", False)) or lockstep is not None
        self._phases = [Phase.GROUND]  # every phase this flight has been in, in order
        self.limits, self.ground_level_m, self.logs = limits, ground_level_m, logs
        self.cfg = config or AgentConfig()
        self.print = print_fn
        self.streamer: SetpointStreamer | None = None
        self._takeover: str | None = None
        self._stale: str | None = None
        self._hold_setpoint: Setpoint | None = None
        self._last_fresh: Telemetry | None = None
        self._track: list[tuple[float, float]] = []
        self._track_t = -math.inf
        self._holds = 0
        self._stage: str | None = None
        self.result: FlightResult | None = None

    @property
    def phase(self) -> Phase:
        return self._phases[-1]

    @property
    def armed_once(self) -> bool:
        """The agent has sent arm: from here on the logs are a flight's."""
        return Phase.CLIMBING in self._phases

    def _enter(self, phase: Phase) -> None:
        if phase is self.phase:
            return
        if phase not in _NEXT[self.phase]:
            raise RuntimeError(f"agent phase {self.phase.value} -> {phase.value} is not a move it makes")
        self._phases.append(phase)

    def _leave(self) -> None:
        """The agent ends the flight itself from here (nothing to leave on the ground or once ended)."""
        if self.phase not in (Phase.GROUND, Phase.ENDED):
            self._enter(Phase.LEAVING)

    @property
    def goal_xy_map(self) -> tuple[float, float] | None:
        """The policy's latest goal estimate (None before its first decision)."""
        decisions = getattr(self, "_decisions", None)
        if not decisions:
            return None
        goal = tuple(decisions[-1]["goal_xy_map"])
        return goal if all(map(math.isfinite, goal)) else None

    # --- helpers --------------------------------------------------------------------------------
    def _sim_now(self) -> float:
        """Sim seconds on the clock the waits measure by (any origin)."""
        if self._vehicle_clock:
            return self.vehicle.telemetry().vehicle_time_s
        return time.monotonic() * self.vehicle.speedup

    def _stale_now(self) -> float:
        """The clock stale telemetry is timed by: sim seconds when paced, else wall (a silent unpaced
        vehicle's own clock stops)."""
        return time.monotonic() * (1.0 if self._vehicle_clock else self.vehicle.speedup)

    def _advance(self) -> None:
        """Lockstep: send the current setpoint, let the vehicle run one setpoint period, read it all."""
        if self.phase in (Phase.STREAMING, Phase.OFFBOARD, Phase.LEAVING) and self.streamer is not None:
            self.streamer.send_once()
        try:
            self._run_to(self.lockstep.now_s + self.cfg.lockstep_period_s)
        except (LockstepError, LinkError) as exc:
            raise _Lost("telemetry_lost", f"lockstep: {exc}") from None

    def _run_to(self, until_s: float) -> float:
        """Run the vehicle to `until_s` and wait for its hold marker. A marker lost on UDP (a burst that
        overflowed the socket) is asked for again: a request for the time already held repeats it."""
        held = self.lockstep.run_until(until_s)
        for wait_wall_s in (1.0, 5.0, 10.0):
            try:
                self.vehicle.sync_through(held, wait_wall_s)
                return held
            except LinkError:
                if wait_wall_s == 10.0:
                    raise
                held = self.lockstep.run_until(held)
        return held

    def _engage_lockstep(self) -> None:
        """Take the vehicle's clock and stop on an even second, so every flight starts at the same phase
        of the vehicle's telemetry schedule (rates divide 2 s); a vehicle held at boot starts from t=0."""
        if hasattr(self.vehicle, "wall_stale_s"):
            self.vehicle.wall_stale_s = None
        try:
            t0 = self.lockstep.run_until(0.0)
            start = 2.0 * math.floor(t0 / 2.0) + 2.0
            while self.lockstep.now_s < start - 1e-6:  # in small runs: a 2 s burst would overflow UDP
                self._run_to(min(start, self.lockstep.now_s + self.cfg.lockstep_period_s))
        except (LockstepError, LinkError) as exc:
            raise FlightError(f"cannot take the vehicle's clock (lockstep): {exc}") from None
        self._event(f"lockstep: the vehicle's clock runs only while the agent waits (from "
                    f"t={self.lockstep.now_s:.2f} s)", statustext=False)

    def _sim_sleep(self, sim_s: float) -> None:
        if self.lockstep is not None:
            end = self.lockstep.now_s + sim_s - 1e-6
            while self.lockstep.now_s < end:
                self._advance()
        elif self._vehicle_clock:
            end = self._sim_now() + sim_s
            seen = self.vehicle.updates()
            deadline = time.monotonic() + max(5.0, sim_s)
            while self._sim_now() < end and time.monotonic() < deadline:
                seen = self.vehicle.wait_update(seen, 0.1)
        else:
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
        if self.phase is Phase.OFFBOARD:
            if t.custom_mode != PX4_OFFBOARD:
                self._takeover = f"vehicle switched to {mode_name(t.custom_mode)}"
                return "stop"
            if not t.armed:
                self._takeover = "vehicle disarmed"
                return "stop"
        return "send"

    # --- phases ---------------------------------------------------------------------------------
    def _wait(self, cond: Callable[[Telemetry], bool], timeout_s: float, what: str, poll_wall_s: float = 0.1,
              watch_takeover: bool = False) -> Telemetry | None:
        """Wait until telemetry satisfies `cond`, waking on each new sample (lockstep: running the clock one
        setpoint period at a time); holds (stale) do not count towards the timeout beyond stale_give_up_s.
        Returns None if a takeover happened while waiting (with watch_takeover)."""
        start = self._sim_now()
        stale_since = stale_sim_since = None
        seen = self.vehicle.updates()
        while True:
            if watch_takeover and self._takeover is not None:
                return None
            t = self.vehicle.telemetry()
            problem = self.limits.telemetry_problem(t)
            if problem is None:
                if stale_since is not None:
                    start += self._sim_now() - stale_sim_since
                    self._event("telemetry fresh again, resuming", SEV_NOTICE)
                    stale_since = None
                self._note_track(t)
                if cond(t):
                    return t
            else:
                if stale_since is None:
                    stale_since, stale_sim_since = self._stale_now(), self._sim_now()
                    self._event(f"holding: {problem}", SEV_WARNING)
                elif self._stale_now() - stale_since > self.cfg.stale_give_up_s:
                    raise _Lost("telemetry_lost", f"{problem} for over {self.cfg.stale_give_up_s:g} s")
            if stale_since is None and self._sim_now() - start > timeout_s:
                raise FlightError(f"timed out after {timeout_s:g} s waiting for {what}")
            if self.lockstep is not None:
                self._advance()
            else:
                seen = self.vehicle.wait_update(seen, poll_wall_s)

    def _wait_ready(self, require_prearm: bool = True) -> Telemetry:
        if self.lockstep is None:
            return self.vehicle.wait_ready(self.cfg.ready_timeout_wall_s, require_prearm)
        # the clock stands still: what the vehicle has not sent by now comes on request or after more sim time
        deadline = time.monotonic() + self.cfg.ready_timeout_wall_s
        while True:
            try:
                return self.vehicle.wait_ready(min(1.0, max(0.1, deadline - time.monotonic())), require_prearm)
            except LinkError:
                if time.monotonic() > deadline:
                    raise
            try:
                self._advance()
            except _Lost as lost:
                raise FlightError(f"vehicle not ready: {lost.detail}") from None

    def preflight(self) -> Telemetry:
        t = self._wait_ready(require_prearm=False)
        announced = self.vehicle.adopt_announced_speedup()
        if announced is None and self.cfg.require_announced_speedup:
            raise FlightError("the simulator announced no speedup (parameter SIM_SPEEDUP): cannot tell "
                              "its sim time from wall time")
        if announced is not None:
            self._event(f"vehicle runs at speedup {'max' if math.isinf(announced) else f'{announced:g}'} "
                        "(SIM_SPEEDUP)", statustext=False)
            if self.logs is not None and not self._vehicle_clock:
                self.logs.tlog.speedup = announced
        self.vehicle_class = check_simulator(self.vehicle, self.cfg.allow_real_vehicle)
        self._event(f"vehicle is a {self.vehicle_class}", statustext=False)
        if t.armed:
            raise FlightError("the vehicle is already armed: the agent only starts from the ground, disarmed")
        return self._ready_to_arm(t)

    def _ready_to_arm(self, t: Telemetry) -> Telemetry:
        """PX4 runs its pre-arm checks for the mode it is in: after a flight that landed it is back in the
        mode the user last chose (Offboard, for the agent), where it cannot arm without a setpoint stream.
        A vehicle failing its checks in any mode but Hold is switched to Hold; then the full readiness."""
        t = self.vehicle.telemetry()
        if t.prearm_ok is False and t.custom_mode != PX4_HOLD:
            self._event(f"vehicle fails its pre-arm checks in {mode_name(t.custom_mode)}: switching to HOLD",
                        statustext=False)
            self.vehicle.set_mode(PX4_HOLD)
        return self._wait_ready()

    # --- pre-arm checks: everything the flight needs, before anything arms ---------------------------
    def prearm_checks(self, instruction: str, landmark_polygons: list, nav_frame: Any) -> Telemetry:
        """Refuse (FlightError, nothing armed) unless telemetry is fresh, the instruction is grounded and
        the policy takes it, and the camera delivers a fresh frame."""
        t = self.vehicle.telemetry()
        problem = self.limits.telemetry_problem(t)
        if problem is not None:
            raise FlightError(f"pre-arm check failed: {problem}; nothing armed")
        if self.cfg.require_landmarks and not landmark_polygons:
            raise FlightError("pre-arm check failed: the instruction is grounded on no landmark; nothing armed")
        try:
            self.policy.reset(instruction, landmark_polygons, frame=nav_frame)
        except (ValueError, HettError) as exc:
            raise FlightError(f"pre-arm check failed: the policy refused the instruction: {exc}; "
                              f"nothing armed") from None
        self._prearm_frame()
        self._event("pre-arm checks passed: fresh telemetry, grounded instruction, fresh camera frame",
                    statustext=False)
        return self.vehicle.telemetry()

    def _frame_round_trip_s(self, sent_wall_s: float) -> float:
        """Sim seconds a capture took; on the vehicle's clock the frame's own time says it (0 here)."""
        if self._vehicle_clock:
            return 0.0
        return (time.monotonic() - sent_wall_s) * self.vehicle.speedup

    def _frame_ages(self, frame, sent_wall_s: float) -> tuple[float, float, float]:
        """(round trip, capture time, age) of a frame, all in sim seconds; the age is the frame's own
        time against the vehicle's clock when both are known, else the round trip."""
        round_trip_s = self._frame_round_trip_s(sent_wall_s)
        cap = float(getattr(frame, "capture_time_s", math.nan))
        vt = self.vehicle.telemetry().vehicle_time_s
        age = vt - cap if math.isfinite(vt) and math.isfinite(cap) else round_trip_s
        return round_trip_s, cap, age

    def _prearm_frame(self) -> None:
        why = ""
        for _ in range(self.cfg.prearm_frame_attempts):
            sent = time.monotonic()
            try:
                frame = self.camera.capture(self.cfg.frame_timeout_wall_s)
            except (OSError, TimeoutError, HettError) as exc:
                why = f"{type(exc).__name__}: {exc}"
                self._sim_sleep(0.5)
                continue
            round_trip_s, cap, age = self._frame_ages(frame, sent)
            if round_trip_s <= self.cfg.max_frame_age_s and age <= self.cfg.max_frame_age_s + 0.5:
                return
            why = f"stale frame (age {max(age, round_trip_s):.2f} s)"
        raise FlightError(f"pre-arm check failed: no fresh camera frame after {self.cfg.prearm_frame_attempts} "
                          f"tries ({why}); nothing armed")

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
        self._enter(Phase.CLIMBING)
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

    def _failsafe_notice(self) -> str | None:
        """The autopilot's failsafe STATUSTEXT around the takeover ("Failsafe: ...", PX4's "Failsafe
        activated ..."): the mode change was the vehicle's own, not an operator's."""
        recent = getattr(self.vehicle, "recent_texts", None)
        if recent is None:
            return None
        window = max(3.0, 5.0 / self.vehicle.speedup)
        return next((t for t in reversed(recent(window)) if "failsafe" in t.lower()), None)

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
        self._enter(Phase.STREAMING)
        if self.lockstep is not None:
            # a slow keep-alive only: should the vehicle free its clock (the agent stalled past its
            # lockstep timeout), setpoints keep coming and it stays in Offboard; a held vehicle's clock
            # stands still, so what this thread sends lands at the held time and changes nothing
            self.streamer.period_wall_s = LOCKSTEP_KEEPALIVE_WALL_S
        self.streamer.start()
        need = int(math.ceil(self.cfg.offboard_warmup_s * self.cfg.setpoint_rate_hz))
        self._sim_sleep(self.cfg.offboard_warmup_s)
        deadline = time.monotonic() + 5.0
        while self.lockstep is None and self.streamer.sent < need and time.monotonic() < deadline:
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
        self._enter(Phase.OFFBOARD)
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
        for _ in range(self.cfg.max_frame_attempts):
            if self._takeover is not None:
                return None
            sent = time.monotonic()
            try:
                frame = self.camera.capture(self.cfg.frame_timeout_wall_s)
            except (OSError, TimeoutError, HettError) as exc:
                self._event(f"holding: camera {type(exc).__name__}: {exc}"[:120], SEV_WARNING)
                self._sim_sleep(0.5)
                continue
            round_trip_s, cap, age = self._frame_ages(frame, sent)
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
        """Decide and step until the policy stops (the policy was reset by the pre-arm checks)."""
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
            timeout = (math.hypot(tx - pose[0], ty - pose[1]) / self.cfg.cruise_speed_m_s
                       + self.cfg.step_timeout_margin_s)
            try:
                reached = functools.partial(self._reached, tx=tx, ty=ty, tz=tz, tyaw=tyaw)
                got = self._wait(reached, timeout, f"step {step}", watch_takeover=True)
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
        self._leave()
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
        if self.lockstep is not None:
            self._engage_lockstep()
        t = self.preflight()
        t = self.prearm_checks(instruction, landmark_polygons, nav_frame)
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
        except Abort as abort:
            outcome, detail = abort.outcome, abort.detail
            with self._no_abort():
                self._end_on_abort(abort)
        except _Lost as lost:
            outcome, detail = lost.outcome, lost.detail
            with self._no_abort():
                died = self.supervisor.child_died() if self.supervisor is not None else None
                if died is not None:  # the link or camera went because the simulator did
                    outcome, detail = died.outcome, died.detail
                    self._end_on_abort(died)
                else:
                    self._event(f"{outcome}: {detail}"[:120], SEV_WARNING)
                    self._leave()
                    land = outcome == "telemetry_lost" and self.cfg.on_link_loss == "land"
                    try:
                        self.vehicle.land() if land else self.vehicle.set_mode(PX4_HOLD)
                    except LinkError as exc:  # the vehicle's own failsafe (COM_OBL_RC_ACT) takes over
                        self._event(f"{'land' if land else 'hold'} command failed: {exc}", SEV_WARNING,
                                    statustext=False)
        except BaseException:
            # an error mid-flight (a refused command, a timeout): leave the vehicle holding
            with self._no_abort():
                if self.streamer is not None and self._takeover is None:
                    self._leave()
                    try:
                        self.vehicle.set_mode(PX4_HOLD)
                    except (LinkError, OSError):
                        pass  # the vehicle's offboard-loss failsafe acts once the stream stops
            raise
        finally:
            if self.streamer is not None:
                with self._no_abort():
                    self.streamer.stop()
            self._enter(Phase.ENDED)
        if outcome == "operator_takeover":
            detail = self._takeover or ""
            notice = self._failsafe_notice()
            if notice is not None:
                outcome, detail = "failsafe", f"{detail}; the vehicle said: {notice}"
            self._event(f"operator took control ({detail}); agent stopped commanding", SEV_WARNING)
        t = self.vehicle.telemetry()
        end = self.pose_of(t) if t.has_position else None
        if end is not None:
            self._track.append((end[0], end[1]))
        path = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in pairwise(self._track))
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


    # --- the supervisor's aborts (a dead thread, the simulator gone, SIGINT / SIGTERM) --------------
    def _no_abort(self):
        """While the flight is being ended, the supervisor raises nothing in this thread."""
        return self.supervisor.deferred() if self.supervisor is not None else contextlib.nullcontext()

    def _end_on_abort(self, abort: Abort) -> None:
        """Hold (unless an operator has the vehicle, or the simulator that was the vehicle is gone), within
        `hold_budget_wall_s`: a dead receive thread means no ACK will ever come."""
        tb = self.supervisor.traceback if self.supervisor is not None else ""
        self._event(f"{abort.outcome}: {abort.detail}"[:200], SEV_WARNING, **({"traceback": tb} if tb else {}))
        self._leave()
        if self.streamer is not None:
            self.streamer.stop()
        if self._takeover is not None or abort.outcome == "simulator_died" or not self.armed_once:
            return
        done: list[BaseException | None] = []

        def hold() -> None:
            try:
                self.vehicle.set_mode(PX4_HOLD)
                done.append(None)
            except (LinkError, OSError) as exc:
                done.append(exc)

        worker = threading.Thread(target=hold, name="abort-hold", daemon=True)
        worker.start()
        worker.join(HOLD_BUDGET_WALL_S)
        if done and done[0] is None:
            self._event("hold commanded and acknowledged", SEV_WARNING)
        else:
            why = f"{done[0]}" if done else f"no ACK within {HOLD_BUDGET_WALL_S:g} s"
            self._event(f"hold commanded ({why}); the vehicle's offboard-loss failsafe acts once setpoints "
                        f"stop", SEV_WARNING, statustext=False)


class _Takeover(Exception):
    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class _Lost(Exception):
    def __init__(self, outcome: str, detail: str):
        super().__init__(detail)
        self.outcome, self.detail = outcome, detail
