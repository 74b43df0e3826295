"""The software vehicle: commander + telemetry + MAVLink links + camera, stepped by one SimClock.

`SimVehicle(config)` runs in-process (start()/stop(), or `with SimVehicle(cfg) as v:`), with ports
chosen by the caller; `hett-uav sim` runs the same class as its own process. One loop thread owns the
vehicle: it waits for datagrams until the next step is due, handles them, then steps the commander and
sends whatever telemetry is due on each link. The camera serves from its own threads and reads the
true pose under the vehicle's lock.

Every received frame goes through `_receive`: counted (sim_bridge.guard), checked against the signing
key when there is one, forwarded to the other links unless it is addressed to the autopilot alone
(PX4's MAVLink forwarding, so a ground station sees the companion computer), then handled.
"""

from __future__ import annotations

import math
import os
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

from hett_uav.citynav.geo import heading_to_yaw  # noqa: E402
from hett_uav.errors import HettError  # noqa: E402
from sim_bridge import telemetry as T  # noqa: E402
from sim_bridge.camera import CameraServer  # noqa: E402
from sim_bridge.clock import SimClock  # noqa: E402
from sim_bridge.commander import MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, SEV_WARNING, Commander, Mode  # noqa: E402
from sim_bridge.dynamics import Setpoint  # noqa: E402
from sim_bridge.guard import RxStats  # noqa: E402
from sim_bridge.link import Link, RxCounters, TcpServer, UdpLink, is_valid  # noqa: E402
from sim_bridge.mission import MissionProtocol  # noqa: E402
from sim_bridge.params import ParamError, ParamStore, decode_value, encode_value  # noqa: E402
from sim_bridge.signing import SignatureChecker, sign_outgoing  # noqa: E402
from sim_bridge.world import World, WorldError  # noqa: E402

MAV_TYPE_GCS = 6
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MAV_CMD_GET_HOME_POSITION = 410
#: Accepted unsigned even when signing is required (radio link status carries no command; as PX4).
UNSIGNED_ALLOWED = {109, 166}  # RADIO_STATUS, RADIO
#: Frames handled per link per step at most; the rest wait in the socket (or the kernel drops them).
MAX_FRAMES_PER_STEP = 256
MAX_COORD_LOCAL_M = 1.0e5
MAX_SPEED_M_S = 100.0
#: Wall seconds a lockstep hold lasts without a word from its client before the clock runs free.
LOCKSTEP_TIMEOUT_WALL_S = 30.0
_WAKE = object()


class BadInput(ValueError):
    """A message whose values the vehicle will not act on (NaN/Inf, out of range, unusable frame)."""


class VehicleError(HettError):
    """A vehicle that cannot start as configured (port in use, start outside the map, ...)."""


@dataclass
class VehicleConfig:
    """How to run the vehicle. Ports: None = endpoint off; bind ports 0 = OS picks."""

    world: World
    start_x_m: float | None = None
    start_y_m: float | None = None
    start_yaw_rad: float = 0.0
    speedup: float | None = 1.0
    dt_s: float = 0.02
    seed: int = 0
    host: str = "127.0.0.1"
    api_port: int | None = 14540
    gcs_port: int | None = 14550
    api_bind_port: int = 0
    gcs_bind_port: int = 0
    tcp_port: int | None = None
    camera_port: int | None = None
    sysid: int = 1
    params: dict[str, float] = field(default_factory=dict)
    signing_key: bytes | None = field(default=None, repr=False)
    require_signing: bool = False
    lockstep: bool = False
    lockstep_timeout_wall_s: float = LOCKSTEP_TIMEOUT_WALL_S
    #: lockstep: stand still at t=0 until the first run-until request (or the lockstep timeout)
    lockstep_hold_at_boot: bool = False
    #: how long that boot hold waits (None: the lockstep timeout)
    lockstep_boot_timeout_wall_s: float | None = None


def _announced_speedup(speedup: float | None) -> float:
    """SIM_SPEEDUP of a vehicle run at `speedup` (None or inf: unpaced, announced as 0)."""
    return 0.0 if speedup is None or math.isinf(speedup) else float(speedup)


class SimVehicle:
    """A PX4-flavoured quadrotor over MAVLink with a CityNav camera."""

    def __init__(self, config: VehicleConfig):
        self.config = config
        w = config.world
        x0 = config.start_x_m if config.start_x_m is not None else w.centre_xy[0]
        y0 = config.start_y_m if config.start_y_m is not None else w.centre_xy[1]
        if not w.contains_xy(x0, y0):
            raise WorldError(f"start ({x0:.1f}, {y0:.1f}) is outside map {w.name} "
                             f"[{w.x_min:.1f}..{w.x_max:.1f}] x [{w.y_min:.1f}..{w.y_max:.1f}]")
        if config.require_signing and config.signing_key is None:
            raise VehicleError("require_signing needs a signing key (--signing-key-file or $HETT_UAV_SIGNING_KEY)")
        if not 1 <= config.sysid <= 250:
            raise VehicleError(f"sysid must be in 1..250, got {config.sysid}")
        self.params = ParamStore({**config.params, "MAV_SYS_ID": config.sysid},
                                 fixed={"SIM_SPEEDUP": _announced_speedup(config.speedup)})
        self.clock = SimClock(config.speedup, config.dt_s,
                              lockstep_timeout_wall_s=config.lockstep_timeout_wall_s if config.lockstep else None)
        if config.lockstep and config.lockstep_hold_at_boot:
            self.clock.hold_at_boot(config.lockstep_boot_timeout_wall_s)
        self.commander = Commander(w, self.params, x0, y0, config.start_yaw_rad, seed=config.seed)
        self.sysid = config.sysid
        self.protocol = MissionProtocol(self.commander.mission, self.commander.mission_changed_by_upload,
                                        self.commander.mission_upload_blocker, self.commander.say)
        self.lock = threading.RLock()
        self.links: list[Link] = []
        self.tcp: TcpServer | None = None
        self.camera: CameraServer | None = None
        self._sel: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_mode = (self.commander.mode, self.commander.armed)
        self._home_version = self.commander.home_version
        self.error: BaseException | None = None
        self.endpoints: dict[str, tuple[str, int]] = {}
        self.endpoint_lines: list[str] = []
        self.trace: list[tuple[float, float, float, float, float]] | None = None
        self._text_id = 0
        self.rx = RxStats()
        self.internal_errors = 0
        self.rx_counters = RxCounters()
        self.signer = SignatureChecker(config.signing_key) if config.signing_key is not None else None
        self._rx_budget: dict[int, int] = {}
        self._throttled: list[Link] = []
        self._link_kw = dict(signing_key=config.signing_key, counters=self.rx_counters)
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Open the sockets and the camera (no thread yet); `start` calls it."""
        if self._sel is not None:
            return
        c = self.config
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, _WAKE)
        self.clock.on_grant = self._wake
        try:
            if c.api_port is not None:
                self._add_udp("api", "onboard", c.api_bind_port, c.api_port)
            if c.gcs_port is not None:
                self._add_udp("gcs", "gcs", c.gcs_bind_port, c.gcs_port)
            if c.tcp_port is not None:
                self.tcp = TcpServer((c.host, c.tcp_port), self.sysid, link_id=2, **self._link_kw)
                self._sel.register(self.tcp, selectors.EVENT_READ, None)
                self.endpoints["tcp"] = self.tcp.local_address
                self.endpoint_lines.append(self.tcp.describe())
            if c.camera_port is not None:
                self.camera = CameraServer(c.world.renderer(), self.true_pose, c.host, c.camera_port,
                                           lockstep=self.clock if self.clock.lockstep else None)
                self.endpoints["camera"] = self.camera.local_address
                self.endpoint_lines.append(self.camera.describe())
        except OSError as exc:
            self.close()
            raise VehicleError(f"cannot open vehicle endpoint: {exc}") from None

    def _add_udp(self, name: str, profile: str, bind_port: int, target_port: int) -> None:
        c = self.config
        avoid = frozenset(p for p in (c.api_port, c.gcs_port) if p)  # the UDP ports its clients bind
        link = UdpLink(name, profile, self.sysid, (c.host, bind_port), (c.host, target_port) if target_port else None,
                       avoid_ports=avoid, link_id=len(self.links), **self._link_kw)
        self.links.append(link)
        self._sel.register(link, selectors.EVENT_READ, link)
        self.endpoints[name] = link.local_address
        self.endpoint_lines.append(link.describe())

    def start(self) -> SimVehicle:
        """Open endpoints and run the vehicle loop in a background thread."""
        if self._thread is not None:
            return self
        self.open()
        if self.camera is not None:
            self.camera.start()
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="sim-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close every endpoint (safe to call twice)."""
        self._stop.set()
        self._wake()  # out of its select at once (a held clock waits there up to 0.5 s)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.close()

    def close(self) -> None:
        if self.camera is not None:
            self.camera.stop()
            self.camera = None
        for link in self.links:
            link.close()
        self.links = []
        if self.tcp is not None:
            self.tcp.close()
            self.tcp = None
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        for sock in (self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._wake_r = self._wake_w = None

    def _wake(self) -> None:
        """Wake the loop from another thread (a lockstep grant or release)."""
        try:
            if self._wake_w is not None:
                self._wake_w.send(b"w")
        except OSError:
            pass  # the pipe is full: the loop is awake anyway

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait_sim(self, sim_s: float, timeout_wall_s: float = 60.0) -> None:
        """Block until sim time has advanced by `sim_s` (for in-process callers)."""
        target = self.clock.now_s + sim_s
        deadline = time.monotonic() + timeout_wall_s
        while self.clock.now_s < target:
            if self.error is not None:
                raise VehicleError(f"vehicle loop failed: {self.error}")
            if time.monotonic() > deadline:
                raise VehicleError(f"sim time did not advance {sim_s} s within {timeout_wall_s} s")
            time.sleep(0.002)

    # ------------------------------------------------------------------ loop
    def _loop(self) -> None:
        self.clock.restart_pacing()
        clock = self.clock
        try:
            while not self._stop.is_set():
                if clock.blocked():
                    self._hold()
                    if not clock.blocked():
                        clock.resume_pacing()
                    continue
                due = clock.wall_due()
                while True:
                    timeout = due - time.monotonic()
                    self._poll(max(timeout, 0.0))
                    if time.monotonic() >= due or self._stop.is_set():
                        break
                self.step()
        except BaseException as exc:  # surfaced by wait_sim and the CLI
            self.error = exc
            raise

    def _hold(self) -> None:
        """Stand still in a lockstep hold: announce it once, serve sockets, give up after the timeout."""
        clock = self.clock
        if clock.hold_pending():
            with self.lock:
                for link in self.links:
                    link.send(T.build(T.SYSTEM_TIME, link.mav, self.commander, None, clock))
            clock.announce()
        self._poll(min(clock.hold_wait_wall_s(), 0.5))
        waited = clock.hold_timeout_wall_s
        if clock.hold_expired():
            with self.lock:
                self.commander.say(SEV_WARNING, f"Lockstep client silent for {waited:g} s "
                                                "(wall): clock runs free")

    def _poll(self, timeout_s: float) -> None:
        if self._sel is None:
            return
        for key, _ in self._sel.select(timeout_s):
            obj = key.fileobj
            if key.data is _WAKE:
                try:
                    while obj.recv(4096):
                        pass
                except OSError:
                    pass
                continue
            if obj is self.tcp:
                client = self.tcp.accept(sum(1 for ln in self.links if not isinstance(ln, UdpLink)))
                if client is not None:
                    self.links.append(client)
                    self._sel.register(client, selectors.EVENT_READ, client)
                continue
            link = key.data
            if link.closed:
                continue
            msgs, more = link.read()
            with self.lock:
                for m in msgs:
                    self._receive(m, link)
            if link.closed and not isinstance(link, UdpLink):
                self._sel.unregister(link)
                link.close()
                self.links.remove(link)
                continue
            used = self._rx_budget.get(id(link), 0) + len(msgs) + (1 if more else 0)
            self._rx_budget[id(link)] = used
            if more and used >= MAX_FRAMES_PER_STEP:
                # over budget this step: stop listening until the next step (a flood waits in the socket)
                self._sel.unregister(link)
                self._throttled.append(link)

    def receive_datagram(self, data: bytes, link) -> None:
        """Handle `data` as if it had arrived on `link` as one datagram (a MemoryLink; in-process tests)."""
        msgs = link.parse_datagram(data)
        with self.lock:
            for m in msgs:
                self._receive(m, link)

    def add_link(self, link: Link) -> Link:
        """Attach a socket-less link (MemoryLink) sharing the vehicle's counters and signing key."""
        link.counters = self.rx_counters
        if self.config.signing_key is not None and not link.signed:
            sign_outgoing(link.mav, self.config.signing_key, 200 + len(self.links))
            link.signed = True
        self.links.append(link)
        return link

    def _unthrottle(self) -> None:
        self._rx_budget.clear()
        for link in self._throttled:
            if self._sel is not None and not link.closed:
                self._sel.register(link, selectors.EVENT_READ, link)
        self._throttled = []

    def _receive(self, msg, link: Link) -> None:
        """Count, authenticate, forward and handle one received frame (lock held)."""
        rx = self.rx
        if not is_valid(msg):
            if msg.get_type() == "BAD_DATA":
                rx.drop("corrupt", str(getattr(msg, "reason", "")))
            else:
                rx.drop("unknown id", msg.get_type())
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.sysid, 1):
            rx.drop("own id", f"{msg.get_type()} claiming to be this autopilot")
            return
        if self.signer is not None:
            why = self.signer.check(msg)
            if why == "unsigned":
                if self.config.require_signing and msg.get_msgId() not in UNSIGNED_ALLOWED:
                    rx.drop("unsigned", f"{msg.get_type()} from {src[0]}/{src[1]}")
                    return
            elif why is not None:
                rx.drop(why, f"{msg.get_type()} from {src[0]}/{src[1]}")
                return
        link.saw(*src)
        self._forward(msg, link)
        try:
            self.handle(msg, link)
        except (ValueError, TypeError, OverflowError, ParamError) as exc:
            # a malformed request must not stop the vehicle; it is counted and reported (rate-limited)
            rx.drop("invalid value", f"{msg.get_type()}: {exc}")
            return
        except Exception as exc:  # a handler bug: the vehicle keeps flying; counted apart so tests catch it
            self.internal_errors += 1
            rx.drop("invalid value", f"internal error on {msg.get_type()}: {exc!r}")
            return
        rx.accept()

    def _forward(self, msg, link: Link) -> None:
        """PX4's MAVLink forwarding: pass a frame to the other links unless it is for the autopilot alone."""
        tsys = getattr(msg, "target_system", 0)
        tcomp = getattr(msg, "target_component", 0)
        if tsys == self.sysid and tcomp == 1:
            return
        raw = None
        for other in self.links:
            if other is link or other.closed:
                continue
            if tsys != 0 and not other.has_seen(tsys, tcomp):
                continue
            if raw is None:
                raw = bytes(msg.get_msgbuf())
            other.forward(raw)

    def run_steps(self, n: int) -> None:
        """Step the vehicle n times right now, serving sockets between steps (no pacing)."""
        for _ in range(n):
            self._poll(0.0)
            self.step()

    def step(self) -> None:
        self._unthrottle()
        with self.lock:
            cmd = self.commander
            now = self.clock.tick()
            cmd.step(now, self.clock.dt_s)
            self._update_rx_health(now)
            self.protocol.poll()
            if self.trace is not None:
                s = cmd.state
                self.trace.append((now, s.x_m, s.y_m, s.z_m, s.yaw_rad))
            if not self.links:
                cmd.events.clear()
                cmd.reached.clear()
                return
            snap = None
            eps = 0.5 * self.clock.dt_s
            urgent = []
            if (cmd.mode, cmd.armed) != self._last_mode:
                self._last_mode = (cmd.mode, cmd.armed)
                urgent.append(T.HEARTBEAT)
            if cmd.home_version != self._home_version:
                self._home_version = cmd.home_version
                urgent.append(T.HOME_POSITION)
            events, cmd.events = cmd.events, []
            reached, cmd.reached = cmd.reached, []
            mission_changed, cmd.mission_changed = cmd.mission_changed, False
            for link in self.links:
                due = link.streams.due(now, eps)
                if not link.origin_announced:  # as PX4: GPS_GLOBAL_ORIGIN unasked, once the origin is set
                    link.origin_announced = True
                    if cmd.origin_time_usec is None:
                        cmd.origin_time_usec = self.clock.time_usec
                    if T.GPS_GLOBAL_ORIGIN not in due:
                        due.append(T.GPS_GLOBAL_ORIGIN)
                for msg_id in urgent:
                    if msg_id not in due:
                        due.append(msg_id)
                if mission_changed and T.MISSION_CURRENT not in due:
                    due.append(T.MISSION_CURRENT)
                for sev, text in events:
                    for msg in self._statustext(link, sev, text):
                        link.send(msg)
                for seq in reached:
                    link.send(link.mav.mission_item_reached_encode(seq))
                for msg_id in due:
                    if snap is None:
                        snap = T.snapshot(cmd)
                    link.send(T.build(msg_id, link.mav, cmd, snap, self.clock))

    def _update_rx_health(self, now_s: float) -> None:
        """Fold the links' counters into `rx`, publish them to SYS_STATUS, announce drops (rate-limited)."""
        rx, c, cmd = self.rx, self.rx_counters, self.commander
        rx.counts["truncated"] = c.truncated
        rx.counts["peer refused"] = c.peers_refused + (self.tcp.refused if self.tcp is not None else 0)
        if self.clock.steps % 10 == 0:
            cmd.comm_drop_rate_cpct = rx.drop_rate_cpct(now_s)
        cmd.comm_errors = min(rx.dropped, 65535)
        text = rx.report(now_s)
        if text:
            cmd.say(SEV_WARNING, text)

    def stats(self) -> dict:
        """Counters for callers and the CLI: frames by outcome, bytes and datagrams in, per-link traffic."""
        with self.lock:
            out = dict(self.rx.counts)
            out.update(dropped=self.rx.dropped, datagrams=self.rx_counters.datagrams, bytes_in=self.rx_counters.bytes,
                       sim_time_s=round(self.clock.now_s, 3),
                       setpoints_refused=self.commander.setpoints_refused,
                       links={ln.name: {"sent": ln.sent, "received": ln.received, "forwarded": ln.forwarded}
                              for ln in self.links})
            if self.camera is not None:
                out["camera"] = self.camera.stats()
        return out

    def _statustext(self, link: Link, severity: int, text: str) -> list:
        """STATUSTEXT, in 50-byte chunks sharing an id when longer (MAVLink 2 chunking)."""
        data = text.encode("utf-8", "replace")
        if len(data) <= 50:
            return [link.mav.statustext_encode(severity, data)]
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
        return [link.mav.statustext_encode(severity, c, self._text_id, i) for i, c in enumerate(chunks)]

    # ------------------------------------------------------------------ state for callers
    def true_pose(self) -> tuple[float, float, float, float, float, float, float, float]:
        """(sim_time_s, x_m, y_m, z_m, yaw_rad, lat_deg, lon_deg, alt_amsl_m): the true pose now."""
        with self.lock:
            s = self.commander.state
            t, x, y, z, yaw = self.clock.now_s, s.x_m, s.y_m, s.z_m, s.yaw_rad
        lat, lon, alt = self.config.world.geo.xy_to_wgs84(x, y, z)
        return (t, x, y, z, yaw, lat, lon, alt)

    # ------------------------------------------------------------------ message handling
    def handle(self, msg, link: Link) -> None:
        """Act on one received message (call with the lock held)."""
        kind = msg.get_type()
        tgt = getattr(msg, "target_system", 0)
        if tgt not in (0, self.sysid):
            return
        if getattr(msg, "target_component", 0) not in (0, 1) and kind not in ("MISSION_ACK",):
            return
        cmd = self.commander
        if kind == "HEARTBEAT":
            if msg.type == MAV_TYPE_GCS:
                cmd.gcs_heartbeat()
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, link)
        elif kind == "SET_MODE":
            mode = Mode.from_custom_mode(msg.custom_mode)
            if mode is not None and msg.base_mode & 1:
                cmd.set_mode(mode)
        elif kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.params.names()):
                self._send_param(link, name, i)
        elif kind == "PARAM_REQUEST_READ":
            self._param_read(msg, link)
        elif kind == "PARAM_SET":
            self._param_set(msg, link)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            cmd.offboard_input(self._offboard_setpoint(msg))
        elif kind == "MISSION_SET_CURRENT":
            cmd.set_mission_current(msg.seq)
        elif kind == "MANUAL_CONTROL":
            def axis(v, lo=-1.0):
                return min(max(v / 1000.0, lo), 1.0)
            cmd.manual_input(axis(msg.x), axis(msg.y), axis(msg.z, 0.0), axis(msg.r))
        else:
            self.protocol.handle(msg, link)

    def _command(self, msg, link: Link) -> None:
        is_int = msg.get_type() == "COMMAND_INT"
        if is_int:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float("nan"), float("nan"), msg.z]
            frame, x_int, y_int = msg.frame, msg.x, msg.y
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            frame, x_int, y_int = 0, None, None
        c = msg.command
        after = None
        if c == MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = math.isfinite(p[0]) and math.isfinite(p[1]) and link.streams.set_interval(
                int(p[0]), p[1], self.clock.now_s)
            result = MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        elif c in (MAV_CMD_REQUEST_MESSAGE, MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, MAV_CMD_GET_HOME_POSITION):
            msg_id = {MAV_CMD_REQUEST_MESSAGE: int(p[0]) if math.isfinite(p[0]) else -1,
                      MAV_CMD_GET_HOME_POSITION: T.HOME_POSITION}.get(
                c, T.AUTOPILOT_VERSION)
            result = MAV_RESULT_ACCEPTED if msg_id in T.STREAMABLE else MAV_RESULT_DENIED
            if result == MAV_RESULT_ACCEPTED:
                after = msg_id
        else:
            try:
                result, _why = self.commander.command(c, p, frame, is_int, x_int, y_int)
            except ParamError as exc:
                self.commander.say(SEV_WARNING, str(exc))
                result = MAV_RESULT_DENIED
        if after is not None:  # as PX4: the requested message first, then the ACK (measured, docs/sim_bridge.md)
            link.send(T.build(after, link.mav, self.commander, T.snapshot(self.commander), self.clock))
        link.send(link.mav.command_ack_encode(c, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if c in (400, 176, 22, 21, 20, 300):
            self._last_mode = (None, None)  # announce the new state at once

    def _send_param(self, link: Link, name: str, index: int) -> None:
        pdef = self.params.definition(name)
        value, ptype = encode_value(pdef, self.params[name])
        link.send(link.mav.param_value_encode(name.encode(), value, ptype, len(self.params), index))

    def _param_read(self, msg, link: Link) -> None:
        try:
            if msg.param_index >= 0:
                name = self.params.name_at(msg.param_index)
            else:
                name = _param_name(msg.param_id)
                self.params.definition(name)
        except ParamError:
            return  # PX4 stays silent about unknown parameters
        self._send_param(link, name, self.params.index_of(name))

    def _param_set(self, msg, link: Link) -> None:
        name = _param_name(msg.param_id)
        try:
            pdef = self.params.definition(name)
            self.params.set(name, decode_value(pdef, msg.param_value, msg.param_type))
        except ParamError as exc:
            self.commander.say(SEV_WARNING, str(exc))
            try:
                self.params.definition(name)
            except ParamError:
                return
        self._send_param(link, name, self.params.index_of(name))

    def _offboard_setpoint(self, msg) -> Setpoint:
        """SET_POSITION_TARGET_* -> Setpoint in xy_map, following the type_mask; BadInput if unusable.

        NaN/Inf in a used field, a position beyond MAX_COORD_LOCAL_M or off the globe, or a speed above
        MAX_SPEED_M_S is refused: the setpoint is ignored (the vehicle keeps the last good one), never
        flown towards.
        """
        cmd = self.commander
        mask = msg.type_mask
        use_pos = not mask & 0b111
        use_vel = not mask & 0b111000
        use_yaw = not mask & 1024
        use_rate = not mask & 2048
        heading_now = math.pi / 2 - cmd.state.yaw_rad
        sp = Setpoint()
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            frame = msg.coordinate_frame
            if frame not in (1, 7, 8, 9):
                raise BadInput(f"frame {frame} not supported")
            n, e, d = msg.x, msg.y, msg.z
            if use_pos and not all(math.isfinite(v) and abs(v) <= MAX_COORD_LOCAL_M for v in (n, e, d)):
                raise BadInput(f"position {n}, {e}, {d} not finite or beyond {MAX_COORD_LOCAL_M:g} m")
            vn, ve, vd = msg.vx, msg.vy, msg.vz
            if frame in (8, 9):
                ch, sh = math.cos(heading_now), math.sin(heading_now)
                n, e = n * ch - e * sh, n * sh + e * ch
                vn, ve = vn * ch - ve * sh, vn * sh + ve * ch
            if use_pos:
                if frame != 1:
                    cn, ce, cd = cmd.origin.xy_to_ned(*cmd.estimated_xyz())
                    n, e, d = n + cn, e + ce, d + cd
                sp.x_m, sp.y_m, sp.z_m = cmd.origin.ned_to_xy(n, e, d)
        else:
            frame = msg.coordinate_frame
            if frame not in (0, 3, 5, 6):
                raise BadInput(f"frame {frame} not supported")
            vn, ve, vd = msg.vx, msg.vy, msg.vz
            if use_pos and not (abs(msg.lat_int) <= 900_000_000 and abs(msg.lon_int) <= 1_800_000_000
                                and math.isfinite(msg.alt) and abs(msg.alt) <= MAX_COORD_LOCAL_M):
                raise BadInput(f"position {msg.lat_int}, {msg.lon_int}, {msg.alt} off the globe or not finite")
            if use_pos:
                sp.x_m, sp.y_m, sp.z_m = cmd.global_to_xy(msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt,
                                                          frame in (3, 6))
        if use_vel:
            if not all(math.isfinite(v) and abs(v) <= MAX_SPEED_M_S for v in (vn, ve, vd)):
                raise BadInput(f"velocity {vn}, {ve}, {vd} not finite or above {MAX_SPEED_M_S:g} m/s")
            sp.vn_m_s, sp.ve_m_s, sp.vu_m_s = vn, ve, -vd
        if use_yaw and math.isfinite(msg.yaw):
            sp.yaw_rad = heading_to_yaw(msg.yaw)
        elif use_rate and math.isfinite(msg.yaw_rate):
            sp.yaw_rate_rad_s = -msg.yaw_rate
        if not (use_pos or use_vel):
            raise BadInput(f"type_mask {mask:#x} uses neither position nor velocity")
        if any(v is not None and not math.isfinite(v)
               for v in (sp.x_m, sp.y_m, sp.z_m, sp.vn_m_s, sp.ve_m_s, sp.vu_m_s)):
            raise BadInput("position not finite after conversion")
        return sp


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.rstrip("\x00")
