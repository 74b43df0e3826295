"""The agent's hold on the vehicle's clock (lockstep), over the camera endpoint.

A vehicle started with `--lockstep` lets one client decide how far its sim time runs: `run_until(t)`
returns once the vehicle stands still at the last step <= t, with the true pose it holds. While the
agent thinks, nothing asks, so the vehicle waits; the flight is then the same at any speedup and on any
load. The vehicle frees its clock when this connection closes or stays silent for its lockstep timeout
(30 s wall by default), so a dead or hung agent cannot freeze it. Wire format: docs/camera-protocol.md.
"""

from __future__ import annotations

import socket
import struct
import time

from hett_uav.errors import HettError
from hett_uav.onboard.camera import CameraError, parse_header
from hett_uav.wire import (
    CAMERA_OP_RUN_UNTIL,
    CAMERA_REQUEST_FMT,
    CAMERA_REQUEST_MAGIC,
    CAMERA_RESPONSE_SIZE,
    CAMERA_RUN_UNTIL_ARG_FMT,
    CAMERA_STATUS_LOCKSTEP_REFUSED,
    CAMERA_STATUS_OK,
    CAMERA_STATUS_TEXT,
    CAMERA_VERSION,
)


class LockstepError(HettError):
    """The vehicle refused lockstep, or stopped answering."""


class LockstepClient:
    """One connection that holds the vehicle's clock; `now_s` is the sim time it holds at."""

    def __init__(self, host: str, port: int, timeout_wall_s: float = 30.0):
        self.host, self.port = host, int(port)
        self.timeout_wall_s = timeout_wall_s
        self.now_s = float("nan")
        self.pose: tuple = ()
        self.requests = 0
        self.wait_wall_s = 0.0
        try:
            self._sock = socket.create_connection((host, self.port), timeout=timeout_wall_s)
        except OSError as exc:
            raise LockstepError(f"cannot connect to the lockstep endpoint {host}:{port}: {exc}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def run_until(self, until_s: float) -> float:
        """Let sim time run to `until_s` (sim seconds since boot); returns the time now held at."""
        req = struct.pack(CAMERA_REQUEST_FMT, CAMERA_REQUEST_MAGIC, CAMERA_VERSION, CAMERA_OP_RUN_UNTIL)
        t0 = time.monotonic()
        try:
            self._sock.sendall(req + struct.pack(CAMERA_RUN_UNTIL_ARG_FMT, float(until_s)))
            head = self._recv(CAMERA_RESPONSE_SIZE)
            fields = parse_header(head)
            text = self._recv(fields[-1]).decode("utf-8", "replace") if fields[-1] else ""
        except (OSError, CameraError) as exc:
            raise LockstepError(f"lockstep endpoint {self.host}:{self.port}: {exc}") from None
        self.wait_wall_s += time.monotonic() - t0
        status = fields[2]
        if status != CAMERA_STATUS_OK:
            what = CAMERA_STATUS_TEXT.get(status, f"status {status}")
            if status == CAMERA_STATUS_LOCKSTEP_REFUSED:
                raise LockstepError(f"{what}: {text}")
            raise LockstepError(f"lockstep request answered with {what}: {text}")
        self.requests += 1
        self.now_s = fields[4]
        self.pose = tuple(fields[4:12])
        return self.now_s

    def _recv(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = self._sock.recv(n - len(buf))
            if not chunk:
                raise CameraError(f"connection closed after {len(buf)} of {n} bytes")
            buf += chunk
        return bytes(buf)

    def close(self) -> None:
        """Give the clock back (the vehicle runs free)."""
        try:
            self._sock.close()
        except OSError:
            pass
