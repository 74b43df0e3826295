"""The agent's side of the MAVLink link: a small `Vehicle` interface, its pymavlink implementation and a fake.

The agent only ever talks to a `Vehicle`: a telemetry snapshot (with the age of each part in sim seconds),
arm, takeoff, mode changes, setpoints and STATUSTEXT. `MavlinkVehicle` implements it over pymavlink
(MAVLink 2, optionally signed) as a companion computer (component 191, MAV_TYPE_ONBOARD_CONTROLLER
heartbeat); `FakeVehicle` implements it in memory so unit tests run in milliseconds.

Sim time. In accelerated runs every timestamp the vehicle sends is sim time, and the agent does not
share the vehicle's clock. Ages are therefore measured on *arrival*: `age_s = wall seconds since the last
message of that kind arrived * speedup`, with `speedup` the ratio the vehicle was started with. When the
vehicle runs slower than that ratio (a loaded CPU) this overestimates ages, which errs towards holding.
With `vehicle_clock=True` (lockstep, or an unpaced vehicle: `speedup` inf) ages and `vehicle_time_s` are
read off the vehicle's own clock instead: the newest `time_boot_ms` received is "now", and a message's
age is now minus the newest `time_boot_ms` at its arrival.

Waiting. The receive thread notifies a condition on every message the agent waits for (positions,
heartbeats, acks, parameter values, SYSTEM_TIME), so `wait_update` and the command waits wake on the
message, not on a polling tick.
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

os.environ["MAVLINK20"] = "1"  # MAVLink 2 (signing, extension fields) before mavutil loads
from pymavlink import mavutil  # noqa: E402

from hett_uav import px4  # noqa: E402
from hett_uav.errors import HettError  # noqa: E402
from hett_uav.onboard.peer_udp import PeerLockedUdp, open_peer_locked  # noqa: E402
from hett_uav.px4 import mode_name  # noqa: E402,F401 (re-exported for callers of the link)
from hett_uav.wire import parse_signing_key  # noqa: E402,F401 (re-exported for callers of the link)
from hett_uav.wire_signing import SignatureVerifier, install_verifier  # noqa: E402

mavlink = mavutil.mavlink

#: The custom modes the agent commands and watches for (numbers from the one table, hett_uav/px4.py).
PX4_OFFBOARD = px4.OFFBOARD.custom_mode
PX4_HOLD = px4.HOLD.custom_mode
PX4_TAKEOFF = px4.TAKEOFF.custom_mode
PX4_LAND = px4.LAND.custom_mode
PX4_RTL = px4.RTL.custom_mode
PX4_POSITION = px4.POSITION.custom_mode

COMPANION_COMPONENT_ID = 191
#: Messages whose arrival wakes a waiter (`wait_update`, command and parameter waits).
WAKE_TYPES = frozenset({"GLOBAL_POSITION_INT", "HEARTBEAT", "COMMAND_ACK", "PARAM_VALUE", "SYSTEM_TIME"})
#: Wall-time pacing for an unpaced vehicle (speedup inf): our heartbeat and the setpoint stream assume
#: it runs at most this many times real time (the vehicle reaches 130-140x on one core).
UNPACED_PACE = 150.0
#: Position + yaw only: velocity, acceleration and yaw-rate fields ignored (the mask MAVSDK uses).
POSITION_YAW_TYPE_MASK = 2552
#: Parameters only simulators have: ours, PX4 SITL's and ArduPilot SITL's.
SIMULATOR_PARAMS = ("SIM_GF_MAP", "SIM_BAT_DRAIN", "SIM_SPEEDUP")
#: The parameter a simulator announces its speedup in (sim seconds per wall second).
SPEEDUP_PARAM = "SIM_SPEEDUP"
#: The streams the agent flies on and the rates it asks for (Hz of the vehicle's time).
#: 20 Hz is 25 cm at 5 m/s; more only costs the receive thread (K times more per wall second at speedup K).
AGENT_STREAMS_HZ = {"GLOBAL_POSITION_INT": 20.0, "ATTITUDE": 20.0, "LOCAL_POSITION_NED": 10.0,
                    "SYS_STATUS": 2.0, "EXTENDED_SYS_STATE": 5.0, "HOME_POSITION": 1.0}
#: Streams PX4 sends on its onboard link by default that the agent never reads, switched off on its own
#: link (SET_MESSAGE_INTERVAL -1): at 5x they are ~1400 of PX4's ~1700 messages per wall second, enough to
#: starve the receive thread on a loaded machine. PX4's own .ulg log keeps them all.
AGENT_STREAMS_OFF = ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "ODOMETRY", "ATTITUDE_TARGET", "SERVO_OUTPUT_RAW",
                     "DISTANCE_SENSOR", "ALTITUDE", "VFR_HUD", "SCALED_PRESSURE")
#: How long to wait for GPS_GLOBAL_ORIGIN before taking the origin from HOME_POSITION's x/y/z.
ORIGIN_GRACE_WALL_S = 2.0


class LinkError(HettError):
    """The vehicle did not answer, refused a command, or the link URL is unusable."""


@dataclass(frozen=True)
class LocalNedSetpoint:
    """A position + yaw target in the vehicle's LOCAL_NED frame (origin: the estimator's, not home)."""

    north_m: float
    east_m: float
    down_m: float
    yaw_ned_rad: float


@dataclass(frozen=True)
class GlobalSetpoint:
    """A position + yaw target in WGS84 with AMSL altitude (SET_POSITION_TARGET_GLOBAL_INT, frame 5)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    yaw_ned_rad: float


Setpoint = LocalNedSetpoint | GlobalSetpoint


@dataclass(frozen=True)
class Telemetry:
    """One snapshot of what the agent knows about the vehicle. Ages are sim seconds; inf = never seen."""

    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_amsl_m: float = math.nan
    alt_rel_m: float = math.nan
    heading_rad: float = math.nan
    north_m: float = math.nan
    east_m: float = math.nan
    down_m: float = math.nan
    armed: bool = False
    custom_mode: int | None = None
    landed: bool | None = None
    home_lat_deg: float = math.nan
    home_lon_deg: float = math.nan
    home_alt_amsl_m: float = math.nan
    home_north_m: float = math.nan  # home in LOCAL_NED (HOME_POSITION x, y, z)
    home_east_m: float = math.nan
    home_down_m: float = math.nan
    origin_lat_deg: float = math.nan  # the estimator's LOCAL_NED origin (see estimator_origin)
    origin_lon_deg: float = math.nan
    origin_alt_amsl_m: float = math.nan
    origin_source: str = ""
    sensors_healthy: bool | None = None
    prearm_ok: bool | None = None  # SYS_STATUS prearm-check health bit; None where the vehicle has none
    autopilot: int | None = None
    position_age_s: float = math.inf
    heartbeat_age_s: float = math.inf
    vehicle_time_s: float = math.nan  # the vehicle's clock (time_boot_ms) extrapolated to now
    battery_pct: float = math.nan  # SYS_STATUS.battery_remaining (nan = not reported)

    @property
    def mode(self) -> str:
        return mode_name(self.custom_mode)

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.position_age_s) and math.isfinite(self.lat_deg)

    @property
    def has_home(self) -> bool:
        return math.isfinite(self.home_lat_deg)

    @property
    def has_origin(self) -> bool:
        return math.isfinite(self.origin_lat_deg)

    @property
    def origin_wgs84(self) -> tuple[float, float, float]:
        """The LOCAL_NED origin (lat_deg, lon_deg, alt_amsl_m): setpoints in LOCAL_NED are relative to it."""
        return self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_amsl_m


def estimator_origin(origin_msg, home_msg) -> tuple[float, float, float, str] | None:
    """(lat_deg, lon_deg, alt_amsl_m, source) of the LOCAL_NED origin, or None while unknown.

    PX4 keeps LOCAL_NED's origin where its estimator started and moves home at every arm, so home is not
    the origin from the second flight of a boot on. GPS_GLOBAL_ORIGIN names the origin; without it, the
    origin follows from HOME_POSITION: home's WGS84 position less its LOCAL_NED x, y, z."""
    if origin_msg is not None:
        return (origin_msg.latitude * 1e-7, origin_msg.longitude * 1e-7, origin_msg.altitude * 1e-3,
                "GPS_GLOBAL_ORIGIN")
    if home_msg is None or not all(math.isfinite(v) for v in (home_msg.x, home_msg.y, home_msg.z)):
        return None
    from hett_uav.citynav.geo import NedFrame

    home = NedFrame(home_msg.latitude * 1e-7, home_msg.longitude * 1e-7, home_msg.altitude * 1e-3)
    lat, lon, alt = home.ned_to_wgs84(-home_msg.x, -home_msg.y, -home_msg.z)
    return lat, lon, alt, "HOME_POSITION x/y/z"


#: SYS_STATUS bit MAV_SYS_STATUS_PREARM_CHECK: PX4 sets it in `health` when its pre-arm checks pass.
SENSOR_PREARM_CHECK = 0x10000000


def prearm_state(sys_status, autopilot: int | None) -> bool | None:
    """Whether the vehicle reports its pre-arm checks passed; None where it does not report them (PX4 always
    does, in the health field only; others only when they list the bit as present)."""
    bits = sys_status.onboard_control_sensors_present | sys_status.onboard_control_sensors_enabled
    if not bits & SENSOR_PREARM_CHECK and autopilot != mavlink.MAV_AUTOPILOT_PX4:
        return None
    return bool(sys_status.onboard_control_sensors_health & SENSOR_PREARM_CHECK)


class Vehicle(Protocol):
    """What the agent needs from a vehicle. Commands raise LinkError when refused or unanswered."""

    speedup: float

    def telemetry(self) -> Telemetry: ...
    def updates(self) -> int: ...
    def wait_update(self, seen: int, timeout_wall_s: float) -> int: ...
    def wait_ready(self, timeout_s: float, require_prearm: bool = True) -> Telemetry: ...
    def simulator_evidence(self, timeout_s: float) -> str | None: ...
    def adopt_announced_speedup(self) -> float | None: ...
    def set_param(self, name: str, value: float) -> float: ...
    def arm(self) -> None: ...
    def takeoff(self) -> None: ...
    def set_mode(self, custom_mode: int) -> None: ...
    def land(self) -> None: ...
    def send_setpoint(self, setpoint: Setpoint) -> None: ...
    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None: ...
    def close(self) -> None: ...


def _open_connection(url: str, target_system: int | None, verifier: SignatureVerifier | None, source_system: int):
    """The pymavlink connection for `url`: `udpin` ones locked to one peer (peer_udp.py), others mavutil's."""
    try:
        conn = open_peer_locked(url, target_system, verifier, source_system, COMPANION_COMPONENT_ID)
        if conn is None:
            conn = mavutil.mavlink_connection(url, source_system=source_system,
                                              source_component=COMPANION_COMPONENT_ID, autoreconnect=True)
    except Exception as exc:  # mavutil raises bare OSError/ValueError on bad URLs
        raise LinkError(f"cannot open MAVLink link {url!r}: {exc}") from None
    return conn


class MavlinkVehicle:
    """A vehicle over pymavlink: one receive thread keeps the telemetry snapshot and our heartbeat going.

    `url` is a mavutil address (`udpin:127.0.0.1:0` binds an OS-chosen port; see `local_port`).
    `on_message(msg, outgoing)` sees every message received and sent (the .tlog writer hooks in here).
    """

    def __init__(self, url: str, speedup: float = 1.0, target_system: int | None = None,
                 source_system: int | None = None,
                 signing_key: bytes | None = None, on_message: Callable[[object, bool], None] | None = None,
                 heartbeat_hz: float = 1.0, vehicle_clock: bool | None = None):
        if not speedup > 0:
            raise LinkError(f"speedup must be > 0, got {speedup!r}")
        self.url = url
        self.speedup = float(speedup)
        #: ages from the vehicle's clock (lockstep or unpaced) instead of wall time * speedup
        self.vehicle_clock = math.isinf(self.speedup) if vehicle_clock is None else bool(vehicle_clock)
        #: with vehicle_clock, a message not renewed for this many wall seconds counts as never seen (a
        #: silent vehicle stops its own clock); None while a lockstep hold stops the clock on purpose
        self.wall_stale_s: float | None = 2.0
        #: None: the system id of the first autopilot heard (PX4 SITL instance N is system N + 1)
        self.target_system = target_system
        self._own_system_given = source_system is not None
        #: what each SET_MESSAGE_INTERVAL of `request_streams` got: message name -> "accepted" or why not
        self.stream_requests: dict[str, str] = {}
        self._on_message = on_message
        if signing_key is not None and len(signing_key) != 32:
            raise LinkError("a MAVLink 2 signing key is 32 bytes")
        self.verifier = SignatureVerifier(signing_key) if signing_key is not None else None
        self.conn = _open_connection(url, target_system, self.verifier, source_system or target_system or 1)
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
            install_verifier(self.conn.mav, self.verifier)
        #: with a key, packets that are unsigned or signed with another key are dropped and counted here
        self.signed = signing_key is not None
        self._parser_signature_rejects = 0
        if on_message is not None:
            self.conn.mav.set_send_callback(self._sent)
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._version = 0
        self._latest_boot_s = math.nan
        self._marker_ms = -1
        self._arrival_vt: dict[str, float] = {}
        self._send_lock = threading.Lock()
        self._state: dict[str, object] = {}
        self._texts: list[tuple[float, int, str]] = []  # the autopilot's STATUSTEXT: (monotonic, severity, text)
        self._arrival: dict[str, float] = {}
        self._boot_s = math.nan
        self._boot_arrival = math.nan
        self._acks: dict[int, tuple[int, float]] = {}
        self._params: dict[str, tuple[float, float]] = {}
        self._heartbeat_hz = heartbeat_hz
        self._heartbeat_period_wall_s = 1.0 / (heartbeat_hz * min(self.speedup, UNPACED_PACE))
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self.messages_received = 0
        self._thread = threading.Thread(target=self._run, name="mavlink-rx", daemon=True)
        self._thread.start()

    # --- plumbing -------------------------------------------------------------------------------
    @property
    def local_port(self) -> int | None:
        """The UDP port this link listens on (for `udpin:...:0`), else None."""
        port = getattr(self.conn, "port", None)
        try:
            return port.getsockname()[1]
        except (AttributeError, OSError):
            return None

    @property
    def signature_rejects(self) -> int:
        """Packets dropped as unsigned or signed with another key (by the parser or the peer lock)."""
        return self._parser_signature_rejects + getattr(self.conn, "signature_failures", 0)

    @property
    def peer_lock(self) -> PeerLockedUdp | None:
        """The peer-locked UDP connection (udpin URLs), else None."""
        return self.conn if isinstance(self.conn, PeerLockedUdp) else None

    def _sent(self, msg, *args, **kwargs) -> None:
        if self._on_message is not None:
            self._on_message(msg, True)

    def _send(self, fn: Callable, *args) -> None:
        with self._send_lock:
            fn(*args)

    def _time_boot_ms(self) -> int:
        if self.vehicle_clock:
            with self._lock:
                latest = self._latest_boot_s
            return int(latest * 1000.0) & 0xFFFFFFFF if math.isfinite(latest) else 0
        return int((time.monotonic() - self._t0) * self.speedup * 1000.0) & 0xFFFFFFFF

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + self._heartbeat_period_wall_s
                try:
                    self._send(self.conn.mav.heartbeat_send, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                               mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)
                except OSError:
                    pass  # udpin has no peer until the vehicle's first packet
            try:
                msg = self.conn.recv_match(blocking=True, timeout=min(0.05, self._heartbeat_period_wall_s))
            except (OSError, struct.error):
                continue
            if msg is None:
                continue
            if self.messages_received == 0:
                next_hb = 0.0  # the first packet gives udpin its peer: introduce ourselves now
            self._handle(msg)

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if self.signed and "signature" in str(getattr(msg, "reason", "")):
                self._parser_signature_rejects += 1
            return
        if self._on_message is not None:
            self._on_message(msg, False)
        if self.target_system is None and not self._adopt_autopilot(msg):
            return
        if msg.get_srcSystem() != self.target_system:
            return
        self.messages_received += 1
        now = time.monotonic()
        with self._lock:
            if mtype == "HEARTBEAT":
                if msg.get_srcComponent() != 1 or msg.type == mavlink.MAV_TYPE_GCS:
                    return
            elif mtype == "COMMAND_ACK":
                self._acks[msg.command] = (msg.result, now)
            elif mtype == "PARAM_VALUE":
                pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
                self._params[pid.rstrip("\x00")] = (msg.param_value, now)
            elif mtype == "STATUSTEXT" and msg.get_srcComponent() == 1:
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self._texts.append((now, int(msg.severity), text.rstrip("\x00")))
                del self._texts[:-20]
            tb = getattr(msg, "time_boot_ms", None)
            if tb is not None and mtype in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "SYSTEM_TIME"):
                if mtype != "SYSTEM_TIME":
                    self._boot_s, self._boot_arrival = tb / 1000.0, now
                if not tb / 1000.0 <= self._latest_boot_s:
                    self._latest_boot_s = tb / 1000.0
                if mtype == "SYSTEM_TIME":
                    self._marker_ms = max(self._marker_ms, int(tb))
            self._state[mtype] = msg
            self._arrival[mtype] = now
            self._arrival_vt[mtype] = self._latest_boot_s if math.isfinite(self._latest_boot_s) else 0.0
            if mtype in WAKE_TYPES:
                self._version += 1
                self._changed.notify_all()

    def recent_texts(self, within_wall_s: float) -> list[str]:
        """The autopilot's STATUSTEXT of the last `within_wall_s` wall seconds (failsafe notices, ...)."""
        now = time.monotonic()
        with self._lock:
            return [text for t, _, text in self._texts if now - t <= within_wall_s]

    def _adopt_autopilot(self, msg) -> bool:
        """Take the sender of the first autopilot HEARTBEAT as the vehicle (as MAVSDK does); a companion
        computer shares its vehicle's system id, so ours follows unless one was given."""
        if msg.get_type() != "HEARTBEAT" or msg.get_srcComponent() != 1 or msg.type == mavlink.MAV_TYPE_GCS \
                or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return False
        self.target_system = msg.get_srcSystem()
        if not self._own_system_given:
            self.conn.mav.srcSystem = self.target_system
        return True

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            self.conn.close()
        except OSError:
            pass

    # --- telemetry ------------------------------------------------------------------------------
    def _age(self, mtype: str, now: float) -> float:
        if self.vehicle_clock:
            t = self._arrival_vt.get(mtype)
            if t is None or not math.isfinite(self._latest_boot_s):
                return math.inf
            if self.wall_stale_s is not None and now - self._arrival[mtype] > self.wall_stale_s:
                return math.inf
            return max(0.0, self._latest_boot_s - t)
        t = self._arrival.get(mtype)
        return math.inf if t is None else (now - t) * self.speedup

    def telemetry(self) -> Telemetry:
        now = time.monotonic()
        with self._lock:
            s = dict(self._state)
            pos_age = self._age("GLOBAL_POSITION_INT", now)
            hb_age = self._age("HEARTBEAT", now)
            if self.vehicle_clock:
                vt = self._latest_boot_s
            else:
                vt = self._boot_s + (now - self._boot_arrival) * self.speedup
        kw: dict[str, object] = {"position_age_s": pos_age, "heartbeat_age_s": hb_age, "vehicle_time_s": vt}
        if (g := s.get("GLOBAL_POSITION_INT")) is not None:
            kw.update(lat_deg=g.lat * 1e-7, lon_deg=g.lon * 1e-7, alt_amsl_m=g.alt * 1e-3,
                      alt_rel_m=g.relative_alt * 1e-3)
            if g.hdg != 65535:
                kw["heading_rad"] = math.radians(g.hdg / 100.0)
        if (a := s.get("ATTITUDE")) is not None:
            kw["heading_rad"] = float(a.yaw)
        if (loc := s.get("LOCAL_POSITION_NED")) is not None:
            kw.update(north_m=loc.x, east_m=loc.y, down_m=loc.z)
        if (hb := s.get("HEARTBEAT")) is not None:
            kw.update(armed=bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), custom_mode=int(hb.custom_mode),
                      autopilot=int(hb.autopilot))
        if (h := s.get("HOME_POSITION")) is not None:
            kw.update(home_lat_deg=h.latitude * 1e-7, home_lon_deg=h.longitude * 1e-7,
                      home_alt_amsl_m=h.altitude * 1e-3, home_north_m=h.x, home_east_m=h.y, home_down_m=h.z)
        origin = estimator_origin(s.get("GPS_GLOBAL_ORIGIN"), h)
        if origin is not None:
            kw.update(origin_lat_deg=origin[0], origin_lon_deg=origin[1], origin_alt_amsl_m=origin[2],
                      origin_source=origin[3])
        if (e := s.get("EXTENDED_SYS_STATE")) is not None:
            kw["landed"] = e.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        if (st := s.get("SYS_STATUS")) is not None:
            need = st.onboard_control_sensors_present & st.onboard_control_sensors_enabled
            kw["sensors_healthy"] = (st.onboard_control_sensors_health & need) == need
            kw["prearm_ok"] = prearm_state(st, kw.get("autopilot"))
            if st.battery_remaining >= 0:
                kw["battery_pct"] = float(st.battery_remaining)
        return Telemetry(**kw)

    def updates(self) -> int:
        """A counter of received messages the agent waits on (for `wait_update`)."""
        with self._lock:
            return self._version

    def wait_update(self, seen: int, timeout_wall_s: float) -> int:
        """Block until a position, heartbeat, ack, parameter or SYSTEM_TIME newer than `seen` arrives
        (or the timeout passes); returns the new counter."""
        with self._changed:
            self._changed.wait_for(lambda: self._version != seen, timeout_wall_s)
            return self._version

    def sync_through(self, vehicle_time_s: float, timeout_wall_s: float = 10.0) -> None:
        """Wait until the vehicle's hold marker (SYSTEM_TIME) for `vehicle_time_s` has arrived: then every
        message the vehicle sent up to that step has been handled. LinkError if it does not come."""
        want = int(round(vehicle_time_s * 1000.0)) - 1
        with self._changed:
            if not self._changed.wait_for(lambda: self._marker_ms >= want, timeout_wall_s):
                raise LinkError(f"no SYSTEM_TIME for vehicle time {vehicle_time_s:.3f} s within "
                                f"{timeout_wall_s:g} s (lockstep hold marker)")

    def _wait_for(self, pred: Callable[[], bool], deadline: float) -> bool:
        with self._changed:
            return self._changed.wait_for(pred, max(0.0, deadline - time.monotonic()))

    def _request_message(self, msg_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE, not waiting for its ACK (the message itself is the answer)."""
        if self.target_system is None:
            return
        self._send(self.conn.mav.command_long_send, self.target_system, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                   float(msg_id), 0, 0, 0, 0, 0, 0)

    def request_streams(self, rates_hz: dict[str, float] | None = None) -> dict[str, str]:
        """Ask for each stream the agent flies on with MAV_CMD_SET_MESSAGE_INTERVAL (rates in the vehicle's
        time) instead of assuming its defaults, and switch off `AGENT_STREAMS_OFF`; a refusal is recorded,
        not fatal (readiness then tells whether the message arrives anyway)."""
        wanted = {name: 1e6 / hz for name, hz in (rates_hz or AGENT_STREAMS_HZ).items()}
        if rates_hz is None:
            wanted.update({name: -1.0 for name in AGENT_STREAMS_OFF})
        for name, interval_us in wanted.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
            try:
                self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us, timeout_s=0.5,
                             retries=2)
                self.stream_requests[name] = "accepted" if interval_us > 0 else "off"
            except LinkError as exc:
                self.stream_requests[name] = str(exc)
                if "no COMMAND_ACK" in str(exc):
                    break  # a vehicle that does not answer this command: do not wait for each of the rest
        return dict(self.stream_requests)

    def readiness_problems(self, t: Telemetry, origin_grace_over: bool = True,
                           require_prearm: bool = True) -> list[str]:
        """What keeps the vehicle from being ready to fly, as it reports itself (empty: ready)."""
        with self._lock:
            has_ess = "EXTENDED_SYS_STATE" in self._state
            has_status = "SYS_STATUS" in self._state
        checks = (
            (t.heartbeat_age_s < 3.0, "autopilot heartbeat"),
            (t.position_age_s < 1.0, "fresh GLOBAL_POSITION_INT"),
            (t.has_home, "HOME_POSITION (home set)"),
            (t.has_origin and (t.origin_source == "GPS_GLOBAL_ORIGIN" or origin_grace_over),
             "estimator origin (GPS_GLOBAL_ORIGIN, or HOME_POSITION x/y/z)"),
            (has_status and t.sensors_healthy is not False, "healthy sensors (SYS_STATUS)"),
            (t.prearm_ok is not False or not require_prearm, "pre-arm checks passed (SYS_STATUS)"),
            (has_ess, "landed state (EXTENDED_SYS_STATE)"),
        )
        return [what for ok, what in checks if not ok]

    def wait_ready(self, timeout_s: float = 30.0, require_prearm: bool = True) -> Telemetry:
        """Wait (wall seconds) until the vehicle reports itself ready: an autopilot heartbeat, the streams the
        agent needs (requested), a position, home, the estimator origin, healthy sensors, pre-arm checks
        passed (PX4 checks them for its current mode: unless `require_prearm`, that one is left to the
        caller) and a landed state. Missing one-shot messages are requested with MAV_CMD_REQUEST_MESSAGE."""
        deadline = time.monotonic() + timeout_s
        next_request = 0.0
        origin_asked_at = None
        streams_asked = False
        while True:
            t = self.telemetry()
            now = time.monotonic()
            if not streams_asked and t.heartbeat_age_s < 3.0:
                streams_asked = True
                self.request_streams()
                continue
            grace_over = origin_asked_at is not None and now - origin_asked_at > ORIGIN_GRACE_WALL_S
            missing = self.readiness_problems(t, grace_over, require_prearm)
            if not missing:
                return t
            if now > deadline:
                raise LinkError(f"vehicle on {self.url} not ready after {timeout_s:.0f} s: no "
                                f"{', '.join(missing)}" + self._not_ready_hint())
            if now >= next_request and t.heartbeat_age_s < math.inf:
                next_request = now + 0.5
                with self._lock:
                    seen = set(self._state)
                for name in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN", "EXTENDED_SYS_STATE"):
                    if name not in seen:
                        self._request_message(getattr(mavlink, f"MAVLINK_MSG_ID_{name}"))
                if origin_asked_at is None:
                    origin_asked_at = now
            self.wait_update(self.updates(), min(0.1, max(0.0, next_request - now)) or 0.1)

    def _not_ready_hint(self) -> str:
        why = ""
        if self.target_system is None:
            why += " (no autopilot HEARTBEAT heard at all: is the vehicle sending to this address?)"
        if self.signature_rejects:
            why += (f" ({self.signature_rejects} packets dropped as unsigned or signed with another key: "
                    f"does the vehicle sign with the same key?)")
        elif self.peer_lock is not None and self.peer_lock.describe_rejects():
            why += f" ({self.peer_lock.describe_rejects()})"
        with self._lock:
            text = self._state.get("STATUSTEXT")
        if text is not None:
            why += f"; its last STATUSTEXT: {text.text!r}"
        return why

    # --- commands -------------------------------------------------------------------------------
    def _require_target(self) -> None:
        if self.target_system is None:
            raise LinkError(f"no autopilot heard on {self.url} yet: nothing to send commands to")

    def command(self, cmd: int, *params: float, timeout_s: float = 1.5, retries: int = 3) -> None:
        """COMMAND_LONG to the autopilot, waiting (wall seconds per try) for its ACK; refusal -> LinkError."""
        self._require_target()
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(retries):
            sent = time.monotonic()
            self._send(self.conn.mav.command_long_send, self.target_system, 1, cmd, attempt, *p)
            if self._wait_for(lambda sent=sent: (a := self._acks.get(cmd)) is not None and a[1] >= sent,
                              sent + timeout_s):
                with self._lock:
                    ack = self._acks.get(cmd)
                    if ack[0] in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
                        return
                    name = mavlink.enums["MAV_RESULT"][ack[0]].name if ack[0] in mavlink.enums["MAV_RESULT"] else ack[0]
                    raise LinkError(f"vehicle refused command {cmd}: {name}")
        raise LinkError(f"no COMMAND_ACK for command {cmd} after {retries} tries")

    def set_param(self, name: str, value: float, timeout_s: float = 1.5) -> float:
        self._require_target()
        for _ in range(3):
            sent = time.monotonic()
            self._send(self.conn.mav.param_set_send, self.target_system, 1, name.encode(), float(value),
                       mavlink.MAV_PARAM_TYPE_REAL32)
            if self._wait_for(lambda sent=sent: (g := self._params.get(name)) is not None and g[1] >= sent,
                              sent + timeout_s):
                with self._lock:
                    got = self._params[name]
                if abs(got[0] - value) > 1e-3 * max(1.0, abs(value)):
                    raise LinkError(f"vehicle kept {name} = {got[0]} instead of {value}")
                return float(got[0])
        raise LinkError(f"no PARAM_VALUE for {name} after PARAM_SET")

    def read_param(self, name: str, timeout_s: float = 0.5) -> float | None:
        self._require_target()
        sent = time.monotonic()
        self._send(self.conn.mav.param_request_read_send, self.target_system, 1, name.encode(), -1)
        if self._wait_for(lambda: (g := self._params.get(name)) is not None and g[1] >= sent, sent + timeout_s):
            with self._lock:
                return float(self._params[name][0])
        return None

    def adopt_announced_speedup(self, timeout_s: float = 1.0, tries: int = 3) -> float | None:
        """Run this link's sim-time arithmetic at the speedup the vehicle announces, and return it.

        A simulator announces it as the parameter SIM_SPEEDUP (sim_bridge; ArduPilot SITL's name), read
        with PARAM_REQUEST_READ like any parameter. A vehicle without it (PX4, a real aircraft) keeps
        the speedup this link was opened with, and None is returned."""
        value = None
        for _ in range(tries):  # UDP may drop a request or its answer
            value = self.read_param(SPEEDUP_PARAM, timeout_s=timeout_s)
            if value is not None:
                break
        if value is None or not math.isfinite(value) or value < 0:
            return None
        if value == 0 and not self.vehicle_clock:
            raise LinkError(f"the vehicle runs unpaced ({SPEEDUP_PARAM} = 0): the agent needs a paced "
                            "vehicle, or lockstep; start it with a finite --speedup")
        self.speedup = math.inf if value == 0 else float(value)
        self._heartbeat_period_wall_s = 1.0 / (self._heartbeat_hz * min(self.speedup, UNPACED_PACE))
        return self.speedup

    def simulator_evidence(self, timeout_s: float = 1.0) -> str | None:
        """Why we believe this is a simulator (a SIM_* parameter it answers for), or None. Two rounds: an
        autopilot that has just booted (PX4 SITL under load) may let the first request go unanswered."""
        for _ in range(2):
            for name in SIMULATOR_PARAMS:
                if self.read_param(name, timeout_s=timeout_s / len(SIMULATOR_PARAMS)) is not None:
                    return f"answers for simulator parameter {name}"
        return None

    def arm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def takeoff(self) -> None:
        nan = math.nan
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan)

    def set_mode(self, custom_mode: int) -> None:
        mode = px4.by_custom_mode(custom_mode)
        if mode is None:
            raise LinkError(f"no PX4 mode has custom_mode {custom_mode}")
        self.command(px4.MAV_CMD_DO_SET_MODE, *mode.do_set_mode_params())

    def land(self) -> None:
        nan = math.nan
        self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan)

    def send_setpoint(self, setpoint: Setpoint) -> None:
        tb = self._time_boot_ms()
        if isinstance(setpoint, LocalNedSetpoint):
            self._send(self.conn.mav.set_position_target_local_ned_send, tb, self.target_system, 1,
                       mavlink.MAV_FRAME_LOCAL_NED, POSITION_YAW_TYPE_MASK, setpoint.north_m, setpoint.east_m,
                       setpoint.down_m, 0, 0, 0, 0, 0, 0, setpoint.yaw_ned_rad, 0)
        elif isinstance(setpoint, GlobalSetpoint):
            self._send(self.conn.mav.set_position_target_global_int_send, tb, self.target_system, 1,
                       mavlink.MAV_FRAME_GLOBAL_INT, POSITION_YAW_TYPE_MASK, int(round(setpoint.lat_deg * 1e7)),
                       int(round(setpoint.lon_deg * 1e7)), setpoint.alt_amsl_m, 0, 0, 0, 0, 0, 0,
                       setpoint.yaw_ned_rad, 0)
        else:
            raise TypeError(f"not a setpoint: {setpoint!r}")

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self._send(self.conn.mav.statustext_send, severity, text.encode("utf-8")[:50])


# ------------------------------------------------------------------------------------------------
@dataclass
class FakeVehicle:
    """An in-memory vehicle: flies straight at `speed_m_s` towards the latest setpoint in Offboard, climbs to
    `takeoff_alt_m` on takeoff. Time runs at `speedup` x wall time. As PX4, its LOCAL_NED origin stays where
    it started (the `home_*` fields give the first home) and home moves to where it is at each arm.

    Offboard is left for Hold when setpoints stop for `offboard_loss_s` (sim time), as PX4 does.
    As sim_bridge's clock, it does not catch up on a stall: at most `max_lag_wall_s` of wall time counts
    between two calls, so a test process starved of CPU (a loaded machine) slows sim time instead of
    losing Offboard; a caller that stops sending while others keep calling still does.
    Test hooks: `freeze_telemetry()` (positions stop arriving), `operator_mode(custom_mode)` (a takeover),
    `is_simulator`, `refuse` (command ids to refuse). `setpoints` records (wall time, setpoint),
    `setpoint_sim_s` the sim time each one arrived at."""

    home_lat_deg: float = 52.4775
    home_lon_deg: float = -1.9020
    home_alt_amsl_m: float = 10.0
    speed_m_s: float = 10.0
    climb_m_s: float = 5.0
    speedup: float = 1.0
    takeoff_alt_m: float = 2.5
    is_simulator: bool = True
    offboard_loss_s: float = 1.0
    max_lag_wall_s: float = 0.05
    refuse: set[int] = field(default_factory=set)
    setpoints: list[tuple[float, Setpoint]] = field(default_factory=list)
    setpoint_sim_s: list[float] = field(default_factory=list)
    statustexts: list[str] = field(default_factory=list)
    commands: list[str] = field(default_factory=list)
    autopilot_texts: list[str] = field(default_factory=list)  # what the "autopilot" announced

    def __post_init__(self):
        from hett_uav.citynav.geo import NedFrame

        self.ned = NedFrame(self.home_lat_deg, self.home_lon_deg, self.home_alt_amsl_m)  # the LOCAL_NED origin
        self.origin_wgs84 = (self.home_lat_deg, self.home_lon_deg, self.home_alt_amsl_m)
        self._home_ned = (0.0, 0.0, 0.0)
        self._lock = threading.Lock()
        self._ned = [0.0, 0.0, 0.0]
        self._yaw = 0.0
        self._armed = False
        self._mode = self._chosen_mode = PX4_HOLD
        self._target: tuple[float, float, float, float] | None = None
        self._last_wall = time.monotonic()
        self._sim_s = 0.0
        self._frozen_at: float | None = None
        self._frozen: Telemetry | None = None
        self._last_setpoint_sim_s = -math.inf
        self._updates = 0
        self.vehicle_clock = False

    def _advance(self) -> None:
        now = time.monotonic()
        dt = min(now - self._last_wall, self.max_lag_wall_s) * self.speedup
        self._last_wall = now
        self._sim_s += dt
        if not self._armed:
            return
        if self._mode == PX4_TAKEOFF:
            goal = (self._ned[0], self._ned[1], -self.takeoff_alt_m, self._yaw)
        elif self._mode == PX4_OFFBOARD and self._target is not None:
            if self._sim_s - self._last_setpoint_sim_s > self.offboard_loss_s:
                self._mode = PX4_HOLD  # offboard loss failsafe, as PX4 with COM_OBL_RC_ACT=5
                return
            goal = self._target
        elif self._mode == PX4_LAND:
            goal = (self._ned[0], self._ned[1], 0.0, self._yaw)
        else:
            return
        dn, de, dd = goal[0] - self._ned[0], goal[1] - self._ned[1], goal[2] - self._ned[2]
        h = math.hypot(dn, de)
        step_h = min(h, self.speed_m_s * dt)
        if h > 0:
            self._ned[0] += dn / h * step_h
            self._ned[1] += de / h * step_h
        self._ned[2] += max(-self.climb_m_s * dt, min(self.climb_m_s * dt, dd))
        self._yaw = goal[3]
        if self._mode == PX4_TAKEOFF and abs(self._ned[2] + self.takeoff_alt_m) < 0.05:
            self._mode = PX4_HOLD
        if self._mode == PX4_LAND and self._ned[2] >= -0.01:
            self._armed = False
            self._mode = self._chosen_mode  # as PX4: back in the mode last chosen (Offboard, for the agent)

    def _prearm_ok(self) -> bool:
        """As PX4, pre-arm checks are for the current mode: Offboard needs a live setpoint stream."""
        return self._armed or self._mode != PX4_OFFBOARD or (
            self._sim_s - self._last_setpoint_sim_s <= self.offboard_loss_s)

    def _snapshot(self) -> Telemetry:
        lat, lon, alt = self.ned.ned_to_wgs84(*self._ned)
        return Telemetry(
            lat_deg=lat, lon_deg=lon, alt_amsl_m=alt, alt_rel_m=self._home_ned[2] - self._ned[2],
            heading_rad=self._yaw,
            north_m=self._ned[0], east_m=self._ned[1], down_m=self._ned[2], armed=self._armed,
            custom_mode=self._mode, landed=self._ned[2] > -0.1, home_lat_deg=self.home_lat_deg,
            home_lon_deg=self.home_lon_deg, home_alt_amsl_m=self.home_alt_amsl_m, home_north_m=self._home_ned[0],
            home_east_m=self._home_ned[1], home_down_m=self._home_ned[2], origin_lat_deg=self.origin_wgs84[0],
            origin_lon_deg=self.origin_wgs84[1], origin_alt_amsl_m=self.origin_wgs84[2],
            origin_source="GPS_GLOBAL_ORIGIN", sensors_healthy=True, prearm_ok=self._prearm_ok(),
            autopilot=mavlink.MAV_AUTOPILOT_PX4, position_age_s=0.0, heartbeat_age_s=0.0, vehicle_time_s=self._sim_s)

    def telemetry(self) -> Telemetry:
        with self._lock:
            self._advance()
            if self._frozen is not None:
                age = self._sim_s - self._frozen_at
                return replace(self._frozen, position_age_s=age, heartbeat_age_s=age, vehicle_time_s=self._sim_s)
            return self._snapshot()

    def updates(self) -> int:
        return self._updates

    def wait_update(self, seen: int, timeout_wall_s: float) -> int:
        """Time moves on by itself here: wake after a short wall interval, as a new sample would."""
        time.sleep(min(timeout_wall_s, 0.01))
        self._updates += 1
        return self._updates

    def freeze_telemetry(self, frozen: bool = True) -> None:
        with self._lock:
            self._advance()
            self._frozen, self._frozen_at = (self._snapshot(), self._sim_s) if frozen else (None, None)

    def operator_mode(self, custom_mode: int) -> None:
        with self._lock:
            self._advance()
            self._mode = custom_mode

    def failsafe(self, custom_mode: int, text: str) -> None:
        """The autopilot's own mode change, announced as PX4 does (a STATUSTEXT)."""
        self.autopilot_texts.append(text)
        self.operator_mode(custom_mode)

    def recent_texts(self, within_wall_s: float) -> list[str]:
        return list(self.autopilot_texts)

    def wait_ready(self, timeout_s: float = 30.0, require_prearm: bool = True) -> Telemetry:
        return self.telemetry()

    def simulator_evidence(self, timeout_s: float = 1.0) -> str | None:
        return "fake vehicle" if self.is_simulator else None

    def adopt_announced_speedup(self) -> float | None:
        return self.speedup if self.is_simulator else None

    def _cmd(self, name: str, cmd_id: int) -> None:
        self.commands.append(name)
        if cmd_id in self.refuse:
            raise LinkError(f"vehicle refused command {cmd_id}: DENIED")

    def set_param(self, name: str, value: float) -> float:
        self.commands.append(f"param {name}={value:g}")
        if name == "MIS_TAKEOFF_ALT":
            self.takeoff_alt_m = float(value)
        return float(value)

    def arm(self) -> None:
        self._cmd("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        with self._lock:
            self._advance()
            if not self._prearm_ok():
                raise LinkError("vehicle refused command 400: pre-arm checks fail in OFFBOARD")
            self._armed = True
            self._home_ned = tuple(self._ned)
            self.home_lat_deg, self.home_lon_deg, self.home_alt_amsl_m = self.ned.ned_to_wgs84(*self._ned)

    def takeoff(self) -> None:
        self._cmd("takeoff", mavlink.MAV_CMD_NAV_TAKEOFF)
        with self._lock:
            if not self._armed:
                raise LinkError("vehicle refused command 22: not armed")
            self._advance()
            self._mode = PX4_TAKEOFF

    def set_mode(self, custom_mode: int) -> None:
        self._cmd(f"mode {mode_name(custom_mode)}", px4.MAV_CMD_DO_SET_MODE)
        with self._lock:
            self._advance()
            if custom_mode == PX4_OFFBOARD and self._sim_s - self._last_setpoint_sim_s > 0.5:
                raise LinkError("vehicle refused command 176: no offboard setpoints streaming")
            self._mode = self._chosen_mode = custom_mode

    def land(self) -> None:
        self._cmd("land", mavlink.MAV_CMD_NAV_LAND)
        with self._lock:
            self._advance()
            self._mode = PX4_LAND

    def send_setpoint(self, setpoint: Setpoint) -> None:
        with self._lock:
            self._advance()
            self.setpoints.append((time.monotonic(), setpoint))
            self.setpoint_sim_s.append(self._sim_s)
            self._last_setpoint_sim_s = self._sim_s
            if isinstance(setpoint, GlobalSetpoint):
                n, e, d = self.ned.wgs84_to_ned(setpoint.lat_deg, setpoint.lon_deg, setpoint.alt_amsl_m)
            else:
                n, e, d = setpoint.north_m, setpoint.east_m, setpoint.down_m
            self._target = (n, e, d, setpoint.yaw_ned_rad)

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.statustexts.append(text)

    def close(self) -> None:
        pass
