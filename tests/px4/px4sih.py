"""PX4 SITL with its SIH quadrotor (../shared/autopilots/px4-sih beside the repository) as a test vehicle.

`Px4Sih` starts `run --home ... --speed K --instance N --workdir DIR` in its own process group, waits for
`Ready for takeoff!`, and stops it (`stop_process_group`: SIGTERM, then SIGKILL) on close. PX4's ports
follow from the instance (README there), so `free_instance()` picks one whose ports are all free right now:
other PX4 runs on the same machine (other test sessions) keep theirs. `$HETT_UAV_PX4_SIH` may name another
`run` script. This is the one PX4 launcher of the tests: tests/px4 flies it with a ground station on its
GCS link (`Rig`), tests/conformance puts relays in front of its links (`vehicles.start_px4`).
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from hett_uav.onboard.simproc import stop_process_group

REPO = Path(__file__).resolve().parents[2]
PX4_ENV = "HETT_UAV_PX4_SIH"


def run_script() -> Path:
    """The PX4 SIH `run` script: $HETT_UAV_PX4_SIH, else shared/autopilots/px4-sih/run beside the repo (or
    inside it, as a device copy has it); the first of those when neither exists."""
    env = os.environ.get(PX4_ENV)
    if env:
        return Path(env)
    found = [base / "autopilots" / "px4-sih" / "run" for base in (REPO.parent / "shared", REPO / "shared")]
    return next((p for p in found if p.exists()), found[0])


def ports(instance: int) -> dict[str, int]:
    """The UDP ports of one PX4 SITL instance (px4-rc.mavlink): who binds each in brackets."""
    n = instance
    return {
        "api_px4": 14580 + n,       # [PX4] onboard API link; it sends to api (below)
        "api": 14540 + n,           # [agent] udpin:127.0.0.1:api
        "gcs_px4": 18570 + n,       # [PX4] ground-station link; answers the first peer that writes to it
        "camera_px4": 14280 + n,    # [PX4] its onboard camera link; it sends to camera (below)
        "camera": 14030 + n,        # [camera] udpin:127.0.0.1:camera
        "gimbal_px4": 13030 + n, "gimbal": 13280 + n, "sih_px4": 19450 + n, "sih": 19410 + n,
    }


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _daemon_socket_free(instance: int) -> bool:
    """PX4's posix daemon listens on /tmp/px4-sock-N; a live one means that instance runs already."""
    path = f"/tmp/px4-sock-{instance}"
    if not os.path.exists(path):
        return True
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        try:
            s.connect(path)
        except OSError:
            return True
    return False


def free_instance(exclude: set[int] = frozenset()) -> int:
    """An instance number in 1..9 whose ports and daemon socket are free (instances above 9 share ports)."""
    candidates = [n for n in range(1, 10) if n not in exclude]
    random.shuffle(candidates)
    for n in candidates:
        if _daemon_socket_free(n) and all(_udp_free(p) for p in ports(n).values()):
            return n
    raise RuntimeError("no free PX4 SITL instance (1..9): all have ports in use")


class Px4Sih:
    """One PX4 SIH process; `lines` collects its console output. `workdir` None: a temporary folder,
    removed on close."""

    def __init__(self, workdir: Path | None = None, home: str | None = None, speed: float = 1.0,
                 instance: int | None = None, ready_timeout_s: float = 60.0):
        script = run_script()
        if not script.exists():
            raise FileNotFoundError(script)
        self._own_workdir = workdir is None
        if workdir is None:
            workdir = Path(tempfile.mkdtemp(prefix="px4-sih-"))
        self.workdir = Path(workdir)
        self.instance = free_instance() if instance is None else instance
        self.ports = ports(self.instance)
        self.sysid = self.instance + 1  # PX4 SITL sets MAV_SYS_ID = instance + 1
        self.speed = speed
        cmd = [str(script), "--speed", f"{speed:g}", "--instance", str(self.instance), "--workdir", str(workdir)]
        if home:
            cmd += ["--home", home]
        self.lines: list[str] = []
        self._ready = threading.Event()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     errors="replace", start_new_session=True, stdin=subprocess.DEVNULL)
        reader = threading.Thread(target=self._read, daemon=True)
        reader.start()
        deadline = time.monotonic() + ready_timeout_s
        while not self._ready.wait(0.1):
            if time.monotonic() > deadline or not self.alive():
                break
        if not self._ready.is_set():
            if not self.alive():
                reader.join(1.0)  # its last lines, for the message
            self.close()
            raise RuntimeError(f"PX4 SIH (instance {self.instance}) printed no 'Ready for takeoff!' in "
                               f"{ready_timeout_s:g} s (exit {self.proc.returncode}): "
                               + " | ".join(self.lines[-5:]))

    def _read(self) -> None:
        try:
            for line in self.proc.stdout:
                self.lines.append(line.rstrip("\n"))
                if "Ready for takeoff" in line:
                    self._ready.set()
        except ValueError:
            pass  # closed by close()

    def said(self, fragment: str) -> bool:
        return any(fragment in ln for ln in list(self.lines))

    def wait_said(self, fragment: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.said(fragment):
                return True
            time.sleep(0.05)
        return False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self, timeout_s: float = 5.0) -> None:
        stop_process_group(self.proc, timeout_s)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._own_workdir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> Px4Sih:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: PX4 parameters the tests set. Take-off and landing take seconds, not a minute, of sim time (defaults:
#: 1.5 m/s climb, 1.5 m/s descent, 0.7 m/s below 5 m). COM_OF_LOSS_T 1 s -> 5 s: at 5x the default is
#: 0.2 s of wall time without a setpoint, and on a loaded shared 2-core machine the agent's process is
#: descheduled that long while HETT runs (seen: PX4 left Offboard mid-episode); 5 s of sim is 1 s of wall.
RIG_PARAMS = {"MPC_TKO_SPEED": 4.0, "MPC_Z_VEL_MAX_UP": 4.0, "MPC_Z_VEL_MAX_DN": 4.0, "MPC_Z_V_AUTO_DN": 4.0,
              "MPC_LAND_ALT1": 6.0, "MPC_LAND_ALT2": 3.0, "MPC_LAND_SPEED": 1.2, "COM_OF_LOSS_T": 5.0}


class Gcs:
    """A pymavlink ground station on PX4's ground-station link (its first peer, so PX4 answers it). A thread
    reads all the time: PX4 streams ~2000 messages per wall second on this link at 5x, and a socket left
    unread for seconds fills up and drops what comes next (the COMMAND_ACK a test waits for)."""

    KEPT = ("HEARTBEAT", "COMMAND_ACK", "PARAM_VALUE", "STATUSTEXT")

    def __init__(self, px4: Px4Sih):
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.mav = mavutil.mavlink
        self.sysid = px4.sysid
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{px4.ports['gcs_px4']}", source_system=255,
                                               source_component=190)
        self.texts: list[str] = []
        self.modes: list[int] = []
        self._kept: list = []  # messages of KEPT kinds from the vehicle's autopilot, in arrival order
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() - last_hb > 0.5:
                last_hb = time.monotonic()
                self.conn.mav.heartbeat_send(self.mav.MAV_TYPE_GCS, self.mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError):
                continue
            if m is None or m.get_srcSystem() != self.sysid or m.get_type() not in self.KEPT:
                continue
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() != 1:
                continue
            with self._lock:
                self._kept.append(m)
                if m.get_type() == "STATUSTEXT":
                    self.texts.append(m.text)
                elif m.get_type() == "HEARTBEAT" and (not self.modes or self.modes[-1] != m.custom_mode):
                    self.modes.append(m.custom_mode)

    def mark(self) -> int:
        """A cursor: `wait(..., since=mark)` looks only at messages that arrived after it."""
        with self._lock:
            return len(self._kept)

    def wait(self, kind: str, cond=None, timeout_s: float = 10.0, since: int | None = None):
        """The first message of `kind` (satisfying `cond`) after `since` (default: now), within the timeout."""
        seen = self.mark() if since is None else since
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                new = self._kept[seen:]
                seen += len(new)
            for m in new:
                if m.get_type() == kind and (cond is None or cond(m)):
                    return m
            if time.monotonic() > deadline:
                raise AssertionError(f"no {kind} from PX4 within {timeout_s} s")
            time.sleep(0.02)

    def set_param(self, name: str, value: float) -> float:
        for _ in range(3):
            since = self.mark()
            self.conn.mav.param_set_send(self.sysid, 1, name.encode(), float(value),
                                         self.mav.MAV_PARAM_TYPE_REAL32)
            try:
                return self.wait("PARAM_VALUE", lambda m: m.param_id == name, 2.0, since).param_value
            except AssertionError:
                continue
        raise AssertionError(f"PX4 did not confirm {name}")

    def command(self, cmd: int, *params: float, timeout_s: float = 5.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        since = self.mark()
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s, since).result

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


class CameraProcess:
    """`hett-uav camera --follow ...` as its own process; `port` is the camera TCP port it printed."""

    def __init__(self, follow_url: str, data_root: Path | str, map_name: str, ready_timeout_s: float = 60.0):
        import re
        import sys

        cmd = [sys.executable, "-m", "hett_uav.cli", "camera", "--follow", follow_url, "--data", str(data_root),
               "--map", map_name]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.lines: list[str] = []
        self.port: int | None = None
        ready = threading.Event()

        def read():
            for line in self.proc.stdout:
                self.lines.append(line.rstrip("\n"))
                if m := re.match(r"camera tcp [0-9.]+:(\d+)", line):
                    self.port = int(m.group(1))
                if line.startswith("camera ready"):
                    ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(ready_timeout_s) or self.port is None:
            self.close()
            raise RuntimeError("hett-uav camera did not become ready: " + " | ".join(self.lines[-5:]))

    @property
    def url(self) -> str:
        return f"tcp://127.0.0.1:{self.port}"

    def close(self) -> None:
        stop_process_group(self.proc, 5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


class Rig:
    """PX4 SIH at `home` + a ground station on its GCS link (RIG_PARAMS set) + the external camera on
    its camera link. Close it to stop them all."""

    def __init__(self, workdir: Path, data_root: Path | str, map_name: str, home: str, speed: float):
        self.px4 = Px4Sih(workdir, home=home, speed=speed)
        self.gcs = self.camera = None
        try:
            self.gcs = Gcs(self.px4)
            self.gcs.wait("HEARTBEAT", timeout_s=20.0)
            for name, value in RIG_PARAMS.items():
                self.gcs.set_param(name, value)
            self.camera = CameraProcess(f"udpin:127.0.0.1:{self.px4.ports['camera']}", data_root, map_name)
        except BaseException:
            self.close()
            raise

    @property
    def api_url(self) -> str:
        return f"udpin:127.0.0.1:{self.px4.ports['api']}"

    def fly_args(self, data_root, map_name: str) -> list[str]:
        """The `hett-uav fly` arguments that fly this PX4 with this camera."""
        return ["--data", str(data_root), "--map", map_name, "--connect", self.api_url,
                "--speedup", f"{self.px4.speed:g}", "--camera", self.camera.url]

    def close(self) -> None:
        for thing in (self.camera, self.gcs, self.px4):
            if thing is not None:
                thing.close()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: PX4's speed factor in the tests: at 5x its heartbeat stays regular on a loaded 2-core machine
#: (measured: gaps <= 0.25 s wall; at 10x up to 0.45 s, past the agent's 3 s sim heartbeat limit).
SPEED = 5.0


def _needs_px4():
    import pytest

    return pytest.mark.skipif(not run_script().exists(),
                              reason=f"PX4 SITL not found at {run_script()} (../shared/autopilots/px4-sih/run "
                                     "beside the repository, or $HETT_UAV_PX4_SIH)")


#: The mark every PX4 test module carries.
needs_px4 = _needs_px4()


def print_home(*args: str) -> str:
    """`hett-uav camera --print-home ARGS`: the LAT,LON,ALT that PX4's run script takes as --home."""
    import sys

    done = subprocess.run([sys.executable, "-m", "hett_uav.cli", "camera", "--print-home", *args],
                          capture_output=True, text=True, timeout=120, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"hett-uav camera --print-home failed: {done.stderr.strip()}")
    return done.stdout.strip()


class FlyProcess:
    """`hett-uav fly ARGS` in the background, its stdout lines collected as they come."""

    def __init__(self, args: list[str]):
        import sys

        self.proc = subprocess.Popen([sys.executable, "-m", "hett_uav.cli", "fly", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(iter(self.proc.stdout.readline, "")),
                                        daemon=True)
        self._reader.start()

    def wait_line(self, fragment: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(fragment in ln for ln in list(self.lines)):
                return True
            if self.proc.poll() is not None:
                self._reader.join(1.0)
                return any(fragment in ln for ln in list(self.lines))
            time.sleep(0.05)
        return False

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait(self, timeout_s: float) -> int:
        rc = self.proc.wait(timeout_s)
        self._reader.join(2.0)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)

    def close(self) -> None:
        self.kill()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
