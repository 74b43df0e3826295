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
from dataclasses import dataclass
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
    """The simulator child process failed to start or died; `returncode` is its exit code, if it exited."""

    def __init__(self, message: str, returncode: int | None = None):
        super().__init__(message)
        self.returncode = returncode


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process_group(proc: subprocess.Popen, timeout_s: float = 5.0) -> int | None:
    """Stop a child started with `start_new_session=True` and what it started: SIGTERM to its process
    group, up to `timeout_s` for it to exit, then SIGKILL and up to `timeout_s` more. Returns its exit
    code (None if even SIGKILL left it running that long). A child that has exited is left alone."""
    if proc.poll() is not None:
        return proc.returncode
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass  # the group is gone; wait() reaps the child
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            continue
    return None


#: The speedup of the simulator `fly` starts when it is given none.
DEFAULT_SPEEDUP = 5.0
#: Wall seconds the simulator `fly` starts stands at t=0 for the agent's first request: the agent loads
#: its policy while the simulator boots, so a busy machine's slow torch import must not start the flight
#: from another state (the simulator dies with the agent, so a long wait costs nothing).
FLY_BOOT_HOLD_WALL_S = 600.0


def _number(v: float) -> str:
    return "max" if math.isinf(v) else repr(float(v))


@dataclass(frozen=True)
class SimLaunch:
    """Everything the simulator child is started with, in one object.

    `fly` builds one from its options and the flight plan; the mission runner builds one from a mission
    file and hands it to `fly` as `fly_args()`, which `from_fly_args` reads back, so the simulator's
    options are spelled in one place. The vehicle announces its speedup (SIM_SPEEDUP) and the agent's
    link reads it there: nobody tells the link again."""

    data_root: Path | None = None  # None: the built-in synthetic city
    map_name: str | None = None  # None: the data root's default map (or the episode's)
    start: tuple[float, ...] | None = None  # x, y[, yaw_rad] in xy_map; None: the map centre (or the episode's)
    speedup: float = DEFAULT_SPEEDUP  # sim seconds per wall second; inf: as fast as the CPU allows
    seed: int = 0  # wind gusts and GPS noise
    gcs_port: int = 0  # UDP port ground-station telemetry goes to (0: none)
    api_port: int = 0  # UDP port the agent listens on (fly sets it once its link is open)
    lockstep: bool = True  # the agent may hold the vehicle's clock (camera endpoint, run-until)
    hold_at_boot: bool = False  # with lockstep: stand still at t=0 until the agent's first request
    boot_hold_wall_s: float | None = None  # how long that boot hold waits (None: the simulator's lockstep timeout)
    params: tuple[tuple[str, float], ...] = ()  # vehicle parameters at boot

    def sim_argv(self) -> list[str]:
        """The `hett-uav sim` arguments (data root and map must be resolved)."""
        if self.data_root is None or self.map_name is None:
            raise SimProcessError("a simulator launch needs a data root and a map")
        argv = ["--data", str(self.data_root), "--map", self.map_name, "--speedup", _number(self.speedup),
                "--api-port", str(self.api_port), "--gcs-port", str(self.gcs_port), "--camera-port", "0",
                "--seed", str(self.seed)]
        if self.lockstep:
            argv += ["--lockstep"] + (["--lockstep-hold-at-boot"] if self.hold_at_boot else [])
            if self.hold_at_boot and self.boot_hold_wall_s is not None:
                argv += ["--lockstep-boot-timeout", repr(float(self.boot_hold_wall_s))]
        if self.start is not None:
            argv += ["--start", ",".join(repr(float(v)) for v in self.start)]
        for name, value in self.params:
            argv += ["--param", f"{name}={value!r}"]
        return argv

    def fly_args(self) -> list[str]:
        """The `hett-uav fly` options that describe this simulator (`from_fly_args` reads them back)."""
        argv = [] if self.data_root is None else ["--data", str(self.data_root)]
        if self.map_name is not None:
            argv += ["--map", self.map_name]
        if self.start is not None:
            argv += ["--start", ",".join(repr(float(v)) for v in self.start)]
        argv += ["--speedup", _number(self.speedup), "--seed", str(self.seed), "--gcs-port", str(self.gcs_port)]
        return argv if self.lockstep else argv + ["--no-lockstep"]

    @classmethod
    def from_fly_args(cls, args) -> SimLaunch:
        """The launch `fly`'s parsed options describe (defaults where they give none)."""
        return cls(data_root=None if args.data is None else Path(args.data), map_name=args.map,
                   start=None if args.start is None else tuple(args.start),
                   speedup=args.speedup or DEFAULT_SPEEDUP, seed=args.seed, gcs_port=args.gcs_port,
                   lockstep=args.lockstep is None or bool(args.lockstep))


class SimProcess:
    """`hett-uav sim` in a child process, started as `launch` says; `camera` and `mavlink` hold the
    endpoints it printed."""

    def __init__(self, launch: SimLaunch, ready_timeout_s: float = 120.0, log_path: Path | None = None,
                 extra_args: list[str] | None = None, wait: bool = True):
        """Start the simulator; with `wait` (the default) return once it printed `sim ready`, else at once
        (call `wait_ready` before using its endpoints), so the caller can load its policy meanwhile."""
        self.launch = launch
        self.ready_timeout_s = ready_timeout_s
        cmd = [sys.executable, "-m", "hett_uav.cli", "sim", *launch.sim_argv(), *(extra_args or [])]
        self.cmd = cmd
        self.lines: list[str] = []
        self.camera: tuple[str, int] | None = None
        self.mavlink: dict[str, tuple[str, str, int]] = {}
        self._stderr_path = log_path
        self._stderr = open(log_path, "ab") if log_path is not None else subprocess.DEVNULL
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        guarded = [sys.executable, "-c", _LAUNCHER, str(os.getpid()), *cmd[1:]]
        self.proc = subprocess.Popen(guarded, stdout=subprocess.PIPE, stderr=self._stderr, text=True, env=env,
                                     start_new_session=True)
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, name="sim-stdout", daemon=True)
        self._reader.start()
        self._deadline = time.monotonic() + ready_timeout_s
        if wait:
            self.wait_ready()

    def wait_ready(self) -> None:
        """Block until the simulator printed `sim ready` (its endpoints are then known); SimProcessError,
        with the simulator stopped, if it exits first or the ready timeout (counted from the start) runs out."""
        while not self._ready.wait(0.05):
            if self.proc.poll() is not None:
                self.close()
                raise SimProcessError(f"the simulator exited with code {self.proc.returncode} before it was ready"
                                      + self._stderr_tail(), returncode=self.proc.returncode)
            if time.monotonic() > self._deadline:
                self.close()
                raise SimProcessError(f"the simulator printed no 'sim ready' within {self.ready_timeout_s:g} s")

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

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop it (`stop_process_group`) and close its pipes."""
        stop_process_group(self.proc, timeout_s)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._stderr is not subprocess.DEVNULL:
            self._stderr.close()

    def __enter__(self) -> SimProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
