"""sim_bridge as a child process: started with `python -m hett_uav.cli sim ...`, endpoints read from stdout.

It runs with `--lockstep` unless told otherwise: the agent may then hold the vehicle's clock while it
decides (a client that does not ask still gets a free-running vehicle).

The agent never imports sim_bridge; it only starts the program and reads the lines it prints
(`camera tcp HOST:PORT ...`, `mavlink-api udp ...`, then `sim ready`).
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from hett_uav.errors import HettError

_CAMERA_RE = re.compile(r"^camera tcp ([0-9.]+):(\d+)")
_MAVLINK_RE = re.compile(r"^mavlink-(\w+) (udp|tcp) ([0-9.]+):(\d+)")


#: Runs the simulator with the parent-death signal set (Linux prctl PR_SET_PDEATHSIG = SIGTERM), so a
#: simulator started by `fly` never outlives the agent, even after `kill -9`; elsewhere a plain exec.
_LAUNCHER = (
    "import os, sys\n"
    "parent = int(sys.argv[1])\n"
    "if sys.platform.startswith('linux'):\n"
    "    import ctypes, signal\n"
    "    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)\n"
    "    if os.getppid() != parent:\n"
    "        sys.exit(0)\n"
    "os.execv(sys.executable, [sys.executable] + sys.argv[2:])\n"
)


class SimProcessError(HettError):
    """The simulator child process failed to start or died."""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimProcess:
    """`hett-uav sim` in a child process; `camera` and `mavlink` hold the endpoints it printed."""

    def __init__(self, data_root: str | Path, map_name: str, api_port: int, gcs_port: int = 0,
                 start: tuple[float, float, float] | None = None, speedup: float = 1.0, seed: int = 0,
                 params: dict[str, float] | None = None, ready_timeout_s: float = 120.0, log_path: Path | None = None,
                 extra_args: list[str] | None = None, lockstep: bool = True):
        cmd = [sys.executable, "-m", "hett_uav.cli", "sim", "--data", str(data_root), "--map", map_name,
               "--speedup", "max" if math.isinf(speedup) else repr(float(speedup)), "--api-port", str(api_port), "--gcs-port", str(gcs_port),
               "--camera-port", "0", "--seed", str(seed)]
        if lockstep:
            cmd.append("--lockstep")
        if start is not None:
            cmd += ["--start", ",".join(repr(float(v)) for v in start)]
        for name, value in (params or {}).items():
            cmd += ["--param", f"{name}={value}"]
        cmd += list(extra_args or [])
        self.cmd = cmd
        self.lines: list[str] = []
        self.camera: tuple[str, int] | None = None
        self.mavlink: dict[str, tuple[str, str, int]] = {}
        self._stderr_path = log_path
        self._stderr = open(log_path, "ab") if log_path is not None else subprocess.DEVNULL
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        launch = [sys.executable, "-c", _LAUNCHER, str(os.getpid()), *cmd[1:]]
        self.proc = subprocess.Popen(launch, stdout=subprocess.PIPE, stderr=self._stderr, text=True, env=env,
                                     start_new_session=True)
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, name="sim-stdout", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + ready_timeout_s
        while not self._ready.wait(0.05):
            if self.proc.poll() is not None:
                self.close()
                raise SimProcessError(f"the simulator exited with code {self.proc.returncode} before it was ready"
                                      + self._stderr_tail())
            if time.monotonic() > deadline:
                self.close()
                raise SimProcessError(f"the simulator printed no 'sim ready' within {ready_timeout_s:g} s")

    def _stderr_tail(self) -> str:
        if self._stderr_path is None:
            return ""
        try:
            tail = Path(self._stderr_path).read_text(errors="replace").strip().splitlines()[-3:]
        except OSError:
            return ""
        return (": " + " | ".join(tail)) if tail else ""

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            if m := _CAMERA_RE.match(line):
                self.camera = (m.group(1), int(m.group(2)))
            elif m := _MAVLINK_RE.match(line):
                self.mavlink[m.group(1)] = (m.group(2), m.group(3), int(m.group(4)))
            elif line.startswith("sim ready"):
                self._ready.set()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self, timeout_s: float = 5.0) -> None:
        """SIGTERM, then SIGKILL if it has not exited; closes its pipes."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout_s)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._stderr is not subprocess.DEVNULL:
            self._stderr.close()

    def __enter__(self) -> "SimProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
