"""The camera: renders the CityNav observation at the vehicle's true pose and serves it over TCP.

Request/response on 127.0.0.1: the client sends a capture request, the server snapshots the vehicle's
true pose and sim time at that instant, renders, and replies with one frame. The wire format is in
docs/camera-protocol.md; the agent-side client is hett_uav.onboard.camera. Both take the format's
constants from hett_uav.wire (the agent must not import sim_bridge).

Hostile clients are bounded: at most MAX_CLIENTS connections at once, admitted fairly. When the table is
full a new connection evicts, first, the oldest newcomer that has not completed a valid request yet; else
an established client idle for over ESTABLISHED_GRACE_S; else the new connection itself is refused. So
connection churn (connect, say nothing, repeat) only ever pushes out other idle newcomers, never the
client that is fetching frames (the agent), and idle connections cannot lock anyone out for long
(`clients_refused` counts refusals). A request must complete within
PARTIAL_REQUEST_S of its first byte, a connection idle for CLIENT_IDLE_S is closed, and a bad request
is answered with status 1 and the connection closed; all are counted (`stats()`).

Lockstep (a vehicle started with `--lockstep`): a connection that sends a run-until request becomes the
clock's one controller until it closes; the vehicle's clock then advances only as far as it asks.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from hett_uav.wire import (  # the wire format, shared with the other end
    CAMERA_OP_CAPTURE as OP_CAPTURE,
    CAMERA_OP_RUN_UNTIL as OP_RUN_UNTIL,
    CAMERA_REQUEST_FMT as REQUEST_FMT,
    CAMERA_REQUEST_MAGIC as REQUEST_MAGIC,
    CAMERA_REQUEST_SIZE as REQUEST_SIZE,
    CAMERA_RESPONSE_FMT as RESPONSE_FMT,
    CAMERA_RESPONSE_MAGIC as RESPONSE_MAGIC,
    CAMERA_RESPONSE_SIZE as RESPONSE_SIZE,  # noqa: F401 (part of this module's protocol surface)
    CAMERA_RUN_UNTIL_ARG_FMT as RUN_UNTIL_ARG_FMT,
    CAMERA_STATUS_BAD_REQUEST as STATUS_BAD_REQUEST,
    CAMERA_STATUS_LOCKSTEP_REFUSED as STATUS_LOCKSTEP_REFUSED,
    CAMERA_STATUS_OK as STATUS_OK,
    CAMERA_STATUS_RENDER_FAILED as STATUS_RENDER_FAILED,
    CAMERA_VERSION as VERSION,
)

MAX_CLIENTS = 8
ESTABLISHED_GRACE_S = 60.0  # an established client idle this long may be evicted for a newcomer
CLIENT_IDLE_S = 300.0
PARTIAL_REQUEST_S = 5.0

#: (capture_time_s, x_m, y_m, z_m, yaw_rad, lat_deg, lon_deg, alt_amsl_m) of the true pose now.
PoseSource = Callable[[], tuple[float, float, float, float, float, float, float, float]]


def encode_frame(seq: int, pose: tuple, rgb: np.ndarray, depth_m: np.ndarray) -> bytes:
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    depth = np.ascontiguousarray(depth_m, dtype="<f4")
    payload = rgb.tobytes() + depth.tobytes()
    head = struct.pack(RESPONSE_FMT, RESPONSE_MAGIC, VERSION, STATUS_OK, seq & 0xFFFFFFFF, *pose,
                       rgb.shape[0], rgb.shape[1], rgb.shape[2], depth.shape[0], depth.shape[1], 0, len(payload))
    return head + payload


def encode_error(status: int, text: str) -> bytes:
    data = text.encode("utf-8")[:4096]
    return struct.pack(RESPONSE_FMT, RESPONSE_MAGIC, VERSION, status, 0, *([0.0] * 8), 0, 0, 0, 0, 0, 0,
                       len(data)) + data


def _recv_exact(conn: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = conn.recv(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


class CameraServer:
    """Serves capture requests on a local TCP port; one thread per client, renders on request."""

    def __init__(self, renderer, pose_source: PoseSource, host: str = "127.0.0.1", port: int = 0,
                 max_clients: int = MAX_CLIENTS, idle_s: float = CLIENT_IDLE_S, lockstep=None):
        self.renderer = renderer
        self.pose_source = pose_source
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(64)  # a burst of connects waits to be admitted (or refused) instead of failing
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: dict[socket.socket, float] = {}  # connection -> wall time of its last request
        self._accepted: dict[socket.socket, float] = {}  # newcomers (no valid request yet) -> accept time
        self._conns_lock = threading.Lock()
        self.frames_served = 0
        self.bad_requests = 0
        self.clients_evicted = 0
        self.clients_timed_out = 0
        self.clients_refused = 0
        self.max_clients = max_clients
        self.idle_s = idle_s
        self.lockstep = lockstep  # the vehicle's SimClock when lockstep is on, else None
        self._controller: socket.socket | None = None
        self.lockstep_requests = 0
        self._accept_thread = threading.Thread(target=self._accept_loop, name="sim-camera-accept", daemon=True)

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def describe(self) -> str:
        host, port = self.local_address
        return f"camera tcp {host}:{port} (docs/camera-protocol.md)"

    def start(self) -> None:
        self._accept_thread.start()

    def capture(self) -> tuple[int, tuple, object]:
        """Snapshot the pose now and render it: (seq, pose, Observation)."""
        pose = self.pose_source()
        obs = self.renderer.render(pose[1], pose[2], pose[3], pose[4])
        with self._lock:
            self._seq += 1
            seq = self._seq
        return seq, pose, obs

    def _accept_loop(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            self._threads = [t for t in self._threads if t.is_alive()]
            if len(self._conns) >= self.max_clients:
                victim = self._pick_victim(time.monotonic())
                if victim is None:
                    self.clients_refused += 1
                    try:
                        conn.close()
                    except OSError:
                        pass
                    continue
                self.clients_evicted += 1
                try:
                    victim.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._conns_lock:
                now = time.monotonic()
                self._conns[conn] = now
                self._accepted[conn] = now
            t = threading.Thread(target=self._serve, args=(conn,), name="sim-camera-client", daemon=True)
            self._threads.append(t)
            t.start()

    def _pick_victim(self, now: float) -> socket.socket | None:
        """Whom a new connection may push out (fair admission, module docstring), removed from the table."""
        with self._conns_lock:
            victim = min(self._accepted, key=self._accepted.get, default=None)
            if victim is None:
                idle = {c: t for c, t in self._conns.items()
                        if now - t > ESTABLISHED_GRACE_S and c is not self._controller}
                victim = min(idle, key=idle.get, default=None)
            if victim is not None:
                self._conns.pop(victim, None)
                self._accepted.pop(victim, None)
            return victim

    def _serve(self, conn: socket.socket) -> None:
        try:
            while not self._stop.is_set():
                try:
                    conn.settimeout(self.idle_s)
                    first = conn.recv(REQUEST_SIZE)
                    if not first:
                        return
                    conn.settimeout(PARTIAL_REQUEST_S)
                    rest = _recv_exact(conn, REQUEST_SIZE - len(first)) if len(first) < REQUEST_SIZE else b""
                except TimeoutError:
                    self.clients_timed_out += 1
                    return
                if rest is None:
                    return
                req = first + rest
                magic, version, op = struct.unpack(REQUEST_FMT, req)
                if magic == REQUEST_MAGIC and version == VERSION:
                    with self._conns_lock:
                        if conn in self._conns:
                            self._conns[conn] = time.monotonic()
                        self._accepted.pop(conn, None)  # a valid request: established
                if magic == REQUEST_MAGIC and version == VERSION and op == OP_RUN_UNTIL:
                    if not self._run_until(conn):
                        return
                    continue
                if magic != REQUEST_MAGIC or version != VERSION or op != OP_CAPTURE:
                    self.bad_requests += 1
                    conn.sendall(encode_error(STATUS_BAD_REQUEST,
                                              f"bad request: magic {magic!r} version {version} op {op}"))
                    return
                try:
                    seq, pose, obs = self.capture()
                    data = encode_frame(seq, pose, obs.rgb, obs.depth_m)
                except Exception as exc:  # the client gets the reason instead of a hang
                    conn.sendall(encode_error(STATUS_RENDER_FAILED, f"render failed: {exc}"))
                    continue
                conn.sendall(data)
                self.frames_served += 1
        except OSError:
            return
        finally:
            if self._controller is conn:
                self._controller = None
                self.lockstep.release()
            with self._conns_lock:
                self._conns.pop(conn, None)
                self._accepted.pop(conn, None)
            try:
                conn.close()
            except OSError:
                pass

    def _run_until(self, conn: socket.socket) -> bool:
        """A lockstep request: run the clock to the requested sim time, answer with the pose held at.

        False when the connection must close (a malformed request)."""
        arg = _recv_exact(conn, struct.calcsize(RUN_UNTIL_ARG_FMT))
        if arg is None:
            return False
        (until_s,) = struct.unpack(RUN_UNTIL_ARG_FMT, arg)
        if not math.isfinite(until_s):
            self.bad_requests += 1
            conn.sendall(encode_error(STATUS_BAD_REQUEST, f"bad request: run-until time {until_s!r}"))
            return False
        why = None
        if self.lockstep is None:
            why = "lockstep is off on this vehicle (start it with --lockstep)"
        elif self._controller not in (None, conn):
            why = "another client holds the lockstep clock"
        if why is not None:
            conn.sendall(encode_error(STATUS_LOCKSTEP_REFUSED, why))
            return True
        self._controller = conn
        self.lockstep_requests += 1
        if self.lockstep.run_until(until_s) is None:
            conn.sendall(encode_error(STATUS_LOCKSTEP_REFUSED, "the vehicle did not reach the requested time"))
            return True
        pose = self.pose_source()
        conn.sendall(struct.pack(RESPONSE_FMT, RESPONSE_MAGIC, VERSION, STATUS_OK, 0, *pose, 0, 0, 0, 0, 0, 0, 0))
        return True

    def stats(self) -> dict:
        return {"frames_served": self.frames_served, "bad_requests": self.bad_requests,
                "clients_evicted": self.clients_evicted, "clients_timed_out": self.clients_timed_out,
                "clients_refused": self.clients_refused,
                "clients": len(self._conns), "lockstep_requests": self.lockstep_requests}

    def stop(self) -> None:
        self._stop.set()
        try:
            self.sock.close()
        except OSError:
            pass
        with self._conns_lock:
            conns = list(self._conns)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._accept_thread.is_alive():
            self._accept_thread.join(timeout=2.0)
        for t in self._threads:
            t.join(timeout=2.0)
