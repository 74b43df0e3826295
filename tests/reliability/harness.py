"""Test rig for faults in flight: a vehicle (`hett-uav sim`) started on its own, an agent (`hett-uav fly
--connect`) in another process, a ground station watching the vehicle's GCS port, and relays between agent
and vehicle that can drop, delay or check what passes.

Everything binds 127.0.0.1 with OS-chosen ports; every process and thread is stopped by `close()`.
Times: `GroundStation.sim_now()` estimates the vehicle's sim clock from the last GLOBAL_POSITION_INT
`time_boot_ms` extrapolated at the vehicle's speedup (the same rule the agent uses, docs/onboard.md).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from hett_uav import px4  # noqa: E402
from hett_uav.citynav.geo import MapGeo, default_anchor  # noqa: E402
from hett_uav.onboard.link import PX4_HOLD, PX4_LAND, PX4_OFFBOARD, PX4_RTL, mode_name  # noqa: E402
from hett_uav.onboard.simproc import SimLaunch, SimProcess, free_udp_port  # noqa: E402

mavlink = mavutil.mavlink
REPO = Path(__file__).resolve().parents[2]

_spec = importlib.util.spec_from_file_location("tinycity", REPO / "tests" / "onboard" / "tinycity.py")
tinycity = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tinycity)

MAP = tinycity.MAP
START = tinycity.START  # (x, y, yaw_rad) in xy_map, the map centre region
X_MIN, Y_MIN, SIZE_M, GROUND_M = tinycity.X_MIN, tinycity.Y_MIN, tinycity.SIZE_M, tinycity.GROUND_M
X_MAX, Y_MAX = X_MIN + SIZE_M, Y_MIN + SIZE_M
FAR_INSTRUCTION = "fly to saint aldate church"  # ~100 m from START: two coarse steps
NEAR_INSTRUCTION = "the royal oak tavern"
SPEEDUP = 10.0
GEO = MapGeo(default_anchor(MAP))


def wait_until(pred, timeout_wall_s: float, what: str, poll_s: float = 0.01):
    deadline = time.monotonic() + timeout_wall_s
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_wall_s:g} s waiting for {what}")
        time.sleep(poll_s)


@dataclass
class Sample:
    wall_s: float
    sim_s: float
    x_m: float
    y_m: float
    z_m: float


class GroundStation:
    """A pymavlink GCS on the vehicle's GCS port: records modes, positions (xy_map) and STATUSTEXT."""

    def __init__(self, port: int, speedup: float = SPEEDUP):
        self.speedup = speedup
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self._lock = threading.Lock()
        self.modes: list[tuple[float, float, int, bool]] = []  # (wall, sim, custom_mode, armed) on change
        self.samples: list[Sample] = []
        self.texts: list[tuple[float, float, str]] = []
        self.acks: list = []
        self.params: dict[str, float] = {}
        self._boot = (math.nan, math.nan)  # (sim seconds, wall arrival)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-gcs", daemon=True)
        self._thread.start()

    def sim_now(self, wall_s: float | None = None) -> float:
        sim, at = self._boot
        return sim + ((time.monotonic() if wall_s is None else wall_s) - at) * self.speedup

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, struct.error):
                continue
            if m is None or m.get_type() == "BAD_DATA" or m.get_srcSystem() != 1:
                continue
            now = time.monotonic()
            kind = m.get_type()
            with self._lock:
                if kind == "GLOBAL_POSITION_INT":
                    self._boot = (m.time_boot_ms / 1000.0, now)
                    x, y, z = GEO.wgs84_to_xy(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
                    self.samples.append(Sample(now, m.time_boot_ms / 1000.0, x, y, z))
                elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                    armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                    if not self.modes or self.modes[-1][2:] != (m.custom_mode, armed):
                        self.modes.append((now, self.sim_now(now), m.custom_mode, armed))
                elif kind == "STATUSTEXT":
                    self.texts.append((now, self.sim_now(now), m.text))
                elif kind == "COMMAND_ACK":
                    self.acks.append(m)
                elif kind == "PARAM_VALUE":
                    self.params[m.param_id] = m.param_value

    # --- what the vehicle did ---------------------------------------------------------------------
    @property
    def mode(self) -> int | None:
        with self._lock:
            return self.modes[-1][2] if self.modes else None

    @property
    def armed(self) -> bool:
        with self._lock:
            return bool(self.modes and self.modes[-1][3])

    def last(self) -> Sample | None:
        with self._lock:
            return self.samples[-1] if self.samples else None

    def samples_since(self, wall_s: float) -> list[Sample]:
        with self._lock:
            return [s for s in self.samples if s.wall_s >= wall_s]

    def mode_changes_since(self, wall_s: float) -> list[tuple[float, float, int, bool]]:
        with self._lock:
            return [m for m in self.modes if m[0] >= wall_s]

    def wait_mode(self, custom_mode: int, timeout_wall_s: float, since_wall_s: float = 0.0):
        """The first change to `custom_mode` after `since_wall_s`: (wall, sim, mode, armed)."""
        def found():
            return next((m for m in self.mode_changes_since(since_wall_s) if m[2] == custom_mode), None)
        return wait_until(found, timeout_wall_s, f"vehicle mode {mode_name(custom_mode)} "
                                                 f"(modes seen: {[mode_name(m[2]) for m in self.modes]})")

    def wait_text(self, fragment: str, timeout_wall_s: float, since_wall_s: float = 0.0):
        def found():
            with self._lock:
                return next((t for t in self.texts if t[0] >= since_wall_s and fragment in t[2]), None)
        return wait_until(found, timeout_wall_s, f"STATUSTEXT containing {fragment!r} (seen: "
                                                 f"{[t[2] for t in self.texts][-8:]})")

    def wait_sim_s(self, sim_s: float) -> None:
        wait_until(lambda: self.sim_now() >= sim_s, max(5.0, 3 * sim_s / self.speedup), f"sim time {sim_s:.1f} s")

    # --- what the operator sends ------------------------------------------------------------------
    def set_mode(self, custom_mode: int) -> None:
        mode = px4.by_custom_mode(custom_mode)
        self.conn.mav.command_long_send(1, 1, px4.MAV_CMD_DO_SET_MODE, 0, *mode.do_set_mode_params(), 0, 0, 0, 0)

    def set_param(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(1, 1, name.encode(), float(value), mavlink.MAV_PARAM_TYPE_REAL32)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()


class UdpRelay:
    """Sits between the vehicle's API port and the agent: forwards both ways unless told to drop.

    The vehicle sends to `vehicle_side_port`; the agent listens on `agent_port` (it binds it with udpin).
    `drop_down` drops vehicle -> agent, `drop_up` agent -> vehicle. `check_up(datagram) -> bool` may veto
    uplink datagrams (the signing gate); `rewrite_down(datagram) -> bytes` may rewrite downlink ones.
    """

    def __init__(self, agent_port: int | None):
        self.agent_port = agent_port  # None until the agent's port is chosen: vehicle frames wait in vain
        self.vside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vside.bind(("127.0.0.1", 0))
        self.aside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.aside.bind(("127.0.0.1", 0))
        self.vehicle_side_port = self.vside.getsockname()[1]
        self.vehicle_addr = None
        self.drop_up = self.drop_down = False
        self.check_up = None
        self.rewrite_down = None
        self.up = self.down = self.dropped_up = self.dropped_down = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-udp-relay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.vside, self.aside], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self.vside:
                    self.vehicle_addr = addr
                    if self.drop_down:
                        self.dropped_down += 1
                        continue
                    if self.rewrite_down is not None:
                        data = self.rewrite_down(data)
                    if self.agent_port is None:
                        continue
                    self.down += 1
                    self._send(self.aside, data, ("127.0.0.1", self.agent_port))
                else:
                    if self.drop_up or self.vehicle_addr is None or (
                            self.check_up is not None and not self.check_up(data)):
                        self.dropped_up += 1
                        continue
                    self.up += 1
                    self._send(self.vside, data, self.vehicle_addr)

    @staticmethod
    def _send(sock, data, addr) -> None:
        try:
            if data:
                sock.sendto(data, addr)
        except OSError:
            pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.vside.close()
        self.aside.close()


CAMERA_REQUEST_SIZE = struct.calcsize("<4sHH")
CAMERA_HEADER_FMT = "<4sHHIdddddddd6HI"
CAMERA_HEADER_SIZE = struct.calcsize(CAMERA_HEADER_FMT)


class CameraRelay:
    """A TCP relay in front of the vehicle's camera. `faults[i]` decides what happens to request i (0-based):
    absent or "ok" = pass; ("late", wall_s) = deliver the frame that much later; "drop" = close the agent's
    connection instead of answering. `default_fault` applies to requests without an entry."""

    def __init__(self, upstream: tuple[str, int]):
        self.upstream = upstream
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(4)
        self.server.settimeout(0.05)
        self.port = self.server.getsockname()[1]
        self.faults: dict[int, object] = {}
        self.default_fault: object = "ok"
        self.requests = 0
        self.log: list[tuple[int, object, float]] = []  # (request, fault, unix time)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._socks: list[socket.socket] = []
        t = threading.Thread(target=self._accept, name="test-camera-relay", daemon=True)
        t.start()
        self._threads.append(t)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self.server.accept()
            except (TimeoutError, OSError):
                continue
            self._socks.append(client)
            t = threading.Thread(target=self._serve, args=(client,), daemon=True)
            t.start()
            self._threads.append(t)

    @staticmethod
    def _recv(sock, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return bytes(buf)

    def _serve(self, client: socket.socket) -> None:
        try:
            up = socket.create_connection(self.upstream, timeout=5.0)
        except OSError:
            client.close()
            return
        self._socks.append(up)
        try:
            while not self._stop.is_set():
                client.settimeout(0.2)
                try:
                    req = self._recv(client, CAMERA_REQUEST_SIZE)
                except TimeoutError:
                    continue
                i = self.requests
                self.requests += 1
                fault = self.faults.get(i, self.default_fault)
                self.log.append((i, fault, time.time()))
                up.sendall(req)
                head = self._recv(up, CAMERA_HEADER_SIZE)
                payload = self._recv(up, struct.unpack(CAMERA_HEADER_FMT, head)[-1])
                if fault == "drop":
                    client.close()
                    return
                if isinstance(fault, tuple) and fault[0] == "late":
                    time.sleep(fault[1])
                client.sendall(head + payload)
        except (OSError, ConnectionError, struct.error):
            pass
        finally:
            for s in (client, up):
                try:
                    s.close()
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        for s in self._socks:
            try:
                s.close()
            except OSError:
                pass
        self.server.close()
        for t in self._threads:
            t.join(timeout=2.0)


class AgentProcess:
    """`python -m hett_uav.cli fly --connect ...` as a child; stdout collected by a thread."""

    def __init__(self, root: Path, api_port: int, camera: tuple[str, int], log_dir: Path,
                 instruction: str = FAR_INSTRUCTION, speedup: float = SPEEDUP, extra: list[str] | None = None,
                 env: dict[str, str] | None = None, png: bool = False):
        self.log_dir = Path(log_dir)
        self.cmd = [sys.executable, "-m", "hett_uav.cli", "fly", "--data", str(root), "--map", MAP,
                    "--connect", f"udpin:127.0.0.1:{api_port}", "--camera", f"tcp://{camera[0]}:{camera[1]}",
                    "--speedup", repr(speedup), "--policy", "scripted", "--instruction", instruction,
                    "--log-dir", str(self.log_dir), *([] if png else ["--no-png"]), "--json", *(extra or [])]
        self.lines: list[str] = []
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})),
                                     start_new_session=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.killed_wall_s: float | None = None
        self.killed_unix_s: float | None = None

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    @property
    def decisions_path(self) -> Path:
        return self.log_dir / "decisions.jsonl"

    def records(self) -> list[dict]:
        """Every line of decisions.jsonl, strictly parsed (a torn line fails the test)."""
        if not self.decisions_path.exists():
            return []
        text = self.decisions_path.read_text(encoding="utf-8")
        return [json.loads(line) for line in text.splitlines() if line]

    def decisions(self) -> list[dict]:
        try:
            return [r for r in self.records() if r["kind"] == "decision"]
        except json.JSONDecodeError:
            return []  # mid-write while the agent runs: the next poll sees the whole line

    def wait_decisions(self, n: int, timeout_wall_s: float = 60.0) -> list[dict]:
        def enough():
            if self.proc.poll() is not None:
                raise AssertionError(f"agent exited ({self.proc.returncode}) before {n} decisions:\n{self.output}")
            d = self.decisions()
            return d if len(d) >= n else None
        return wait_until(enough, timeout_wall_s, f"{n} agent decisions")

    def kill9(self) -> None:
        self.killed_wall_s, self.killed_unix_s = time.monotonic(), time.time()
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def wait(self, timeout_wall_s: float = 60.0) -> int:
        try:
            rc = self.proc.wait(timeout_wall_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"agent still running after {timeout_wall_s:g} s:\n{self.output}") from None
        self._reader.join(timeout=2.0)
        return rc

    def summary(self) -> dict:
        return json.loads(self.lines[-1])

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self._reader.join(timeout=2.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


@dataclass
class Rig:
    """A vehicle started on its own, a ground station on its GCS port, optionally relays and an agent."""

    root: Path
    tmp: Path
    params: dict[str, float] = field(default_factory=dict)
    speedup: float = SPEEDUP
    relay: bool = False
    camera_relay: bool = False
    start: tuple[float, float, float] = START
    sim_args: list[str] = field(default_factory=list)

    def __post_init__(self):
        self._closers = []
        # the agent binds its port last; it is chosen when nothing of the rig binds an OS-chosen port
        # after it (the relay's sockets, the sim's links), or one of those could land on it; without a
        # relay the sim sends there, and its own ports keep off its targets
        self.agent_port = None if self.relay else free_udp_port()
        self.udp_relay = UdpRelay(self.agent_port) if self.relay else None
        if self.udp_relay is not None:
            self._closers.append(self.udp_relay.close)
        api_port = self.udp_relay.vehicle_side_port if self.udp_relay else self.agent_port
        gcs_port = free_udp_port()
        self.gcs = GroundStation(gcs_port, self.speedup)
        self._closers.append(self.gcs.close)
        try:
            launch = SimLaunch(data_root=self.root, map_name=MAP, start=self.start, speedup=self.speedup,
                               api_port=api_port, gcs_port=gcs_port, params=tuple((self.params or {}).items()))
            self.sim = SimProcess(launch, log_path=self.tmp / "sim.log", ready_timeout_s=60.0,
                                  extra_args=self.sim_args)
        except BaseException:
            self.close()
            raise
        self._closers.insert(0, self.sim.close)
        if self.udp_relay is not None:
            self.agent_port = self.udp_relay.agent_port = free_udp_port()
        self.camera = self.sim.camera
        self.cam_relay = None
        if self.camera_relay:
            self.cam_relay = CameraRelay(self.camera)
            self._closers.insert(0, self.cam_relay.close)
            self.camera = ("127.0.0.1", self.cam_relay.port)
        self.agent: AgentProcess | None = None

    def start_agent(self, instruction: str = FAR_INSTRUCTION, extra: list[str] | None = None,
                    env: dict[str, str] | None = None, png: bool = False) -> AgentProcess:
        self.agent = AgentProcess(self.root, self.agent_port, self.camera, self.tmp / "logs", instruction,
                                  self.speedup, extra, env, png)
        self._closers.insert(0, self.agent.close)
        return self.agent

    def wait_offboard(self, timeout_wall_s: float = 60.0):
        return self.gcs.wait_mode(PX4_OFFBOARD, timeout_wall_s)

    def close(self) -> None:
        for fn in self._closers:
            try:
                fn()
            except Exception:  # noqa: BLE001 - cleanup must reach every process
                pass
        self._closers.clear()


def horizontal_m(a: Sample, b: Sample) -> float:
    return math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)


def read_tlog(path: Path) -> list:
    """Every message of a .tlog through mavutil (raises if it cannot be read to the end)."""
    log = mavutil.mavlink_connection(str(path), robust_parsing=False)
    out = []
    try:
        while True:
            m = log.recv_match()
            if m is None:
                break
            out.append(m)
    finally:
        log.close()
    return out


__all__ = ["PX4_HOLD", "PX4_LAND", "PX4_OFFBOARD", "PX4_RTL", "mode_name"]
