"""Helpers for the vehicle tests: a small synthetic map, free ports, a pymavlink ground station.

A module of its own (not conftest) so that `from sim_helpers import ...` cannot pick up another test
folder's conftest.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from hett_uav.citynav.raster import MapRaster  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # mavutil was imported earlier without MAVLINK20=1
    mavutil.set_dialect("ardupilotmega")

GROUND_M = 12.0


def free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def thread_cpu_s(thread) -> float:
    """CPU seconds `thread` has used: a cost that a loaded machine does not inflate, unlike wall time."""
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def make_raster(size_px: int = 2000, seed: int = 3) -> MapRaster:
    """A 200 m x 200 m map at 0.1 m: textured ground and a few boxes of known height."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size_px, 0:size_px]
    rgb = np.stack([(xx * 255 // size_px), (yy * 255 // size_px), ((xx // 50 + yy // 50) % 2) * 200],
                   -1).astype(np.uint8)
    height = np.full((size_px, size_px), np.nan, np.float32)
    for _ in range(6):
        r, c = rng.integers(100, size_px - 300, 2)
        height[r:r + 200, c:c + 200] = GROUND_M + float(rng.uniform(5, 30))
        rgb[r:r + 200, c:c + 200] = rng.integers(0, 255, 3)
    height[::7, ::5] = np.where(np.isnan(height[::7, ::5]), GROUND_M, height[::7, ::5])
    return MapRaster("birmingham_block_99", rgb, height, x_min=-100.0, y_max=100.0, res_m=0.1, ground_level_m=GROUND_M)


class Gcs:
    """A pymavlink ground station listening on a free UDP port (the vehicle sends to it)."""

    def __init__(self, port: int, sysid: int = 255, heartbeat: bool = True):
        self.port = port
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=190)
        self.heartbeat = heartbeat
        self._last_hb = 0.0
        self.texts: list[str] = []

    def _beat(self):
        if not getattr(self.conn, "clients", None):
            return  # udpin: nowhere to send until the vehicle has spoken
        if self.heartbeat and time.monotonic() - self._last_hb > 0.2:
            self._last_hb = time.monotonic()
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)

    def recv(self, timeout_s: float = 0.05):
        self._beat()
        m = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if m is not None and m.get_type() == "STATUSTEXT":
            self.texts.append(m.text)
        return m

    def wait_text(self, fragment: str, timeout_s: float = 10.0) -> str:
        """A STATUSTEXT containing fragment (case-insensitive), seen before or within the timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            for t in self.texts:
                if fragment.lower() in t.lower():
                    return t
            if time.monotonic() > deadline:
                raise AssertionError(f"no STATUSTEXT with {fragment!r} within {timeout_s} s; saw {self.texts}")
            self.recv()

    def wait(self, kind: str | list[str], cond=None, timeout_s: float = 10.0):
        """The next message of a kind (that satisfies cond) within a wall timeout, else AssertionError."""
        kinds = [kind] if isinstance(kind, str) else kind
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.recv()
            if m is not None and m.get_type() in kinds and (cond is None or cond(m)):
                return m
        raise AssertionError(f"no {kinds} within {timeout_s} s")

    def wait_heartbeat(self, timeout_s: float = 10.0):
        return self.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout_s)

    def wait_armable(self, timeout_s: float = 10.0):
        return self.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & 0x10000000, timeout_s)

    def command(self, cmd: int, *params: float, timeout_s: float = 5.0, tries: int = 1) -> int:
        """COMMAND_LONG and its ACK's result. tries > 1 retransmits, as ground stations do, with the
        confirmation field counting up, each try waiting timeout_s."""
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(tries - 1):
            self.conn.mav.command_long_send(1, 1, cmd, confirmation, *p)
            try:
                return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s).result
            except AssertionError:
                pass
        self.conn.mav.command_long_send(1, 1, cmd, tries - 1, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s).result

    def command_int(self, cmd: int, frame: int, params4, x: int, y: int, z: float, timeout_s: float = 5.0) -> int:
        self.conn.mav.command_int_send(1, 1, frame, cmd, 0, 0, *params4, x, y, z)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s).result

    def set_mode(self, main: int, sub: int = 0) -> int:
        return self.command(176, 1, main, sub)

    def wait_mode(self, custom_mode: int, timeout_s: float = 10.0):
        return self.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == custom_mode, timeout_s)

    def set_param(self, name: str, value: float, int_param: bool = False):
        import struct

        if int_param:
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            self.conn.mav.param_set_send(1, 1, name.encode(), wire, 6)
        else:
            self.conn.mav.param_set_send(1, 1, name.encode(), value, 9)
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name, 5.0)

    def drain(self):
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def close(self):
        self.conn.close()


def nan7():
    return [math.nan] * 7


# beside this interpreter (a virtualenv's bin/), else on PATH
MAVPROXY = str(Path(sys.executable).parent / "mavproxy.py")
if not Path(MAVPROXY).exists():
    MAVPROXY = shutil.which("mavproxy.py") or MAVPROXY


def wait_for(pred, timeout_s: float, poll_s: float = 0.05) -> bool:
    """Poll `pred` until it holds (True) or `timeout_s` of wall time has passed (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    return False


class Mavproxy:
    """MAVProxy as a subprocess on a ground-station UDP port: commands on stdin, its output lines collected."""

    def __init__(self, port: int, workdir: Path):
        self.proc = subprocess.Popen(
            [MAVPROXY, f"--master=udpin:127.0.0.1:{port}", "--cmd=set param_ftp false", "--nowait",
             f"--state-basedir={workdir}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=workdir)
        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(iter(self.proc.stdout.readline, "")), daemon=True).start()

    def send(self, cmd: str) -> None:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def said(self, pattern: str) -> bool:
        return any(re.search(pattern, ln) for ln in list(self.lines))

    def stop(self) -> None:
        """`exit`, then kill if it has not ended within 10 s."""
        try:
            self.send("exit")
        except (BrokenPipeError, OSError):
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
