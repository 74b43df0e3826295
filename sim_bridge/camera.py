"""The camera: renders the CityNav observation at the vehicle's true pose and serves it over TCP.

Request/response on 127.0.0.1: the client sends a capture request, the server snapshots the vehicle's
true pose and sim time at that instant, renders, and replies with one frame. The wire format is in
docs/camera-protocol.md; the agent-side client is hett_uav.onboard.camera (which must not import
sim_bridge, so the format constants are repeated there; a test checks both agree).
"""

from __future__ import annotations

import socket
import struct
import threading
from typing import Callable

import numpy as np

REQUEST_FMT = "<4sHH"
REQUEST_MAGIC = b"HCRQ"
RESPONSE_FMT = "<4sHHIdddddddd6HI"
RESPONSE_MAGIC = b"HCFR"
VERSION = 1
OP_CAPTURE = 1
STATUS_OK, STATUS_BAD_REQUEST, STATUS_RENDER_FAILED = 0, 1, 2
REQUEST_SIZE = struct.calcsize(REQUEST_FMT)
RESPONSE_SIZE = struct.calcsize(RESPONSE_FMT)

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
    return struct.pack(RESPONSE_FMT, RESPONSE_MAGIC, VERSION, status, 0, *([0.0] * 8), 0, 0, 0, 0, 0, 0, len(data)) + data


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

    def __init__(self, renderer, pose_source: PoseSource, host: str = "127.0.0.1", port: int = 0):
        self.renderer = renderer
        self.pose_source = pose_source
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(4)
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: set[socket.socket] = set()
        self.frames_served = 0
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
            except socket.timeout:
                continue
            except OSError:
                break
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conns.add(conn)
            t = threading.Thread(target=self._serve, args=(conn,), name="sim-camera-client", daemon=True)
            self._threads.append(t)
            t.start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            while not self._stop.is_set():
                req = _recv_exact(conn, REQUEST_SIZE)
                if req is None:
                    return
                magic, version, op = struct.unpack(REQUEST_FMT, req)
                if magic != REQUEST_MAGIC or version != VERSION or op != OP_CAPTURE:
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
            self._conns.discard(conn)
            try:
                conn.close()
            except OSError:
                pass

    def stop(self) -> None:
        self._stop.set()
        try:
            self.sock.close()
        except OSError:
            pass
        for c in list(self._conns):
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._accept_thread.is_alive():
            self._accept_thread.join(timeout=2.0)
        for t in self._threads:
            t.join(timeout=2.0)
