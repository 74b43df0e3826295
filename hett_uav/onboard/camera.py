"""Camera client: asks the vehicle's camera for a frame ("capture now") over local TCP.

Wire format: docs/camera-protocol.md. This module does not import sim_bridge (the agent only talks
to the vehicle over MAVLink and this socket); the format's constants come from hett_uav.wire.
Every frame carries its capture time (sim seconds) and the true pose it was rendered at, so a caller
can reject a stale frame against telemetry time.
"""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass

import numpy as np

from hett_uav.errors import HettError
from hett_uav.wire import (  # the wire format, shared with the other end
    CAMERA_MAX_PAYLOAD_BYTES as MAX_PAYLOAD_BYTES,
    CAMERA_OP_CAPTURE as OP_CAPTURE,
    CAMERA_REQUEST_FMT as REQUEST_FMT,
    CAMERA_REQUEST_MAGIC as REQUEST_MAGIC,
    CAMERA_RESPONSE_FMT as RESPONSE_FMT,
    CAMERA_RESPONSE_MAGIC as RESPONSE_MAGIC,
    CAMERA_RESPONSE_SIZE as RESPONSE_SIZE,
    CAMERA_STATUS_TEXT as STATUS_TEXT,
    CAMERA_VERSION as VERSION,
)


class CameraError(HettError):
    """The camera could not be reached, or sent something that is not a valid frame."""


@dataclass
class Frame:
    """One camera frame: RGB (H, W, 3) uint8, depth_m (H, W) float32, and where/when it was taken."""

    seq: int
    capture_time_s: float
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rgb: np.ndarray
    depth_m: np.ndarray


def parse_header(head: bytes) -> tuple:
    """Unpack and check a response header; raises CameraError naming the bad field."""
    if len(head) != RESPONSE_SIZE:
        raise CameraError(f"camera header: expected {RESPONSE_SIZE} bytes, got {len(head)}")
    fields = struct.unpack(RESPONSE_FMT, head)
    magic, version = fields[0], fields[1]
    if magic != RESPONSE_MAGIC:
        raise CameraError(f"camera header: bad magic {magic!r} (expected {RESPONSE_MAGIC!r})")
    if version != VERSION:
        raise CameraError(f"camera header: protocol version {version}, this client speaks {VERSION}")
    if fields[-1] > MAX_PAYLOAD_BYTES:
        raise CameraError(f"camera header: payload of {fields[-1]} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return fields


def decode_frame(fields: tuple, payload: bytes) -> Frame:
    """Header fields + payload -> Frame, checking every size."""
    (_, _, status, seq, t, x, y, z, yaw, lat, lon, alt, rh, rw, rc, dh, dw, _res, nbytes) = fields
    if status != 0:
        text = payload.decode("utf-8", "replace")
        raise CameraError(f"camera refused: {STATUS_TEXT.get(status, f'status {status}')}: {text}")
    if rc != 3:
        raise CameraError(f"camera frame: rgb has {rc} channels, expected 3")
    want = rh * rw * rc + dh * dw * 4
    if nbytes != want or len(payload) != want:
        raise CameraError(f"camera frame: payload {len(payload)} bytes (header says {nbytes}), "
                          f"sizes rgb {rh}x{rw}x{rc} + depth {dh}x{dw} float32 need {want}")
    rgb = np.frombuffer(payload, dtype=np.uint8, count=rh * rw * rc).reshape(rh, rw, rc)
    depth = np.frombuffer(payload, dtype="<f4", offset=rh * rw * rc).reshape(dh, dw).astype(np.float32)
    return Frame(seq, t, x, y, z, yaw, lat, lon, alt, rgb, depth)


class CameraClient:
    """A connection to the vehicle's camera endpoint; `capture()` returns a fresh frame."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, connect_timeout_s: float = 5.0):
        if not 0 < int(port) < 65536:
            raise CameraError(f"camera port must be in 1..65535, got {port}")
        self.host, self.port = host, int(port)
        self._connect_timeout_s = connect_timeout_s
        self._sock: socket.socket | None = None

    def connect(self) -> None:
        if self._sock is not None:
            return
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self._connect_timeout_s)
        except OSError as exc:
            raise CameraError(f"cannot connect to camera at {self.host}:{self.port}: {exc}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def capture(self, timeout_s: float = 5.0) -> Frame:
        """Request a frame rendered now and wait for it (wall-clock timeout)."""
        self.connect()
        deadline = time.monotonic() + timeout_s
        try:
            self._sock.sendall(struct.pack(REQUEST_FMT, REQUEST_MAGIC, VERSION, OP_CAPTURE))
            fields = parse_header(self._recv(RESPONSE_SIZE, deadline))
            payload = self._recv(fields[-1], deadline)
        except CameraError:
            self.close()
            raise
        except OSError as exc:
            self.close()
            raise CameraError(f"camera at {self.host}:{self.port}: {exc}") from None
        return decode_frame(fields, payload)

    def _recv(self, n: int, deadline: float) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise CameraError(f"camera at {self.host}:{self.port}: timed out with {len(buf)} of {n} bytes")
            self._sock.settimeout(left)
            try:
                chunk = self._sock.recv(min(n - len(buf), 1 << 20))
            except TimeoutError:
                continue
            if not chunk:
                raise CameraError(f"camera at {self.host}:{self.port}: connection closed after "
                                  f"{len(buf)} of {n} bytes (short frame)")
            buf += chunk
        return bytes(buf)

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def __enter__(self) -> CameraClient:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
