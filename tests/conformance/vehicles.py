"""The two vehicles of the differential suite, started the same way: `hett-uav sim` and real PX4 SIH.

Each `Vehicle` gives its two MAVLink links (onboard API, ground station) as UDP ports on 127.0.0.1 that a
client reaches with `udpout:` (pymavlink) / `udpout://` (MAVSDK) / `--master=udpout:` (MAVProxy). The
vehicle answers whoever sends to that port.

PX4 is started by the PX4 tests' launcher (tests/px4/px4sih.py `Px4Sih`). It answers only the first
address that writes to a UDP link (`mavlink_receiver`: the client source is latched once), and its ports
are fixed by `--instance`. So each PX4 link gets a small relay here whose vehicle side is that first
writer, and whose client side (a port the OS chose) forwards to every client heard; clients can then come
and go, as they can with sim_bridge, which answers every peer itself.
"""

from __future__ import annotations

import os
import re
import select
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from hett_uav.onboard.simproc import free_udp_port, stop_process_group

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "px4"))
from px4sih import (  # noqa: E402
    PX4_ENV,
    Px4Sih,
    free_instance,
    ports as px4_ports,
    run_script,
)

#: PX4 SITL sends ~1500 datagrams/s on a link at 4x; the default 208 KiB socket buffer holds ~0.15 s of
#: them, less than a loaded 2-core machine may keep a test process off the CPU
RCVBUF_BYTES = 4 << 20
SPEED = 4.0  # sim seconds per wall second on both vehicles: MAVSDK's 20 Hz setpoints stay 5 Hz in sim time


def px4_run_script() -> Path | None:
    """PX4 SIH's run script (px4sih.run_script), None when it is not there."""
    p = run_script()
    return p if p.exists() else None


class UdpRelay:
    """Forwards datagrams between one vehicle UDP port and any number of clients on an OS-chosen port."""

    def __init__(self, vehicle_port: int):
        self.vehicle_addr = ("127.0.0.1", vehicle_port)
        self.to_vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to_vehicle.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        self.to_vehicle.bind(("127.0.0.1", 0))
        self.for_clients = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.for_clients.bind(("127.0.0.1", 0))
        self.port = self.for_clients.getsockname()[1]
        self.clients: dict[tuple[str, int], float] = {}
        self.heard_vehicle = threading.Event()
        self._first = b""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"relay-{vehicle_port}", daemon=True)

    def start(self, first_datagram: bytes) -> None:
        """Latch the vehicle onto this relay (a MAVLink heartbeat, resent until it answers), then forward."""
        self._first = first_datagram
        self._thread.start()

    def _run(self) -> None:
        socks = [self.to_vehicle, self.for_clients]
        last_hello = 0.0
        while not self._stop.is_set():
            if not self.heard_vehicle.is_set() and time.monotonic() - last_hello > 0.5:
                last_hello = time.monotonic()
                try:
                    self.to_vehicle.sendto(self._first, self.vehicle_addr)
                except OSError:
                    pass
            ready, _, _ = select.select(socks, [], [], 0.1)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.for_clients:
                    self.clients[addr] = time.monotonic()
                    self.to_vehicle.sendto(data, self.vehicle_addr)
                    continue
                self.heard_vehicle.set()
                for c in list(self.clients):
                    try:
                        self.for_clients.sendto(data, c)
                    except OSError:
                        self.clients.pop(c, None)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2)
        self.to_vehicle.close()
        self.for_clients.close()


class BootListener:
    """What a vehicle's API link sends unasked from boot, to the port it sends to before any client writes
    (PX4's 14540+N, sim_bridge's --api-port): bound before the vehicle starts, it keeps (time_boot_ms of
    the latest timed message, message) for the first `window_s` of vehicle time, or until the vehicle stops
    sending there (PX4 turns to the first peer that writes to it: the relay)."""

    def __init__(self, port: int = 0, window_s: float = 4.0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        self.sock.bind(("127.0.0.1", port))
        self.port = self.sock.getsockname()[1]
        self.window_ms = int(window_s * 1000)
        self.messages: list[tuple[int, object]] = []
        self.done = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"boot-{self.port}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink.dialects.v20 import common

        mav = common.MAVLink(None)
        mav.robust_parsing = True
        boot_ms, last_rx, start = 0, None, time.monotonic()
        try:
            while boot_ms <= self.window_ms and time.monotonic() - start < 180.0:
                if not select.select([self.sock], [], [], 0.2)[0]:
                    if last_rx is not None and time.monotonic() - last_rx > 3.0:
                        return  # the vehicle sends elsewhere now
                    continue
                data = self.sock.recv(65535)
                last_rx = time.monotonic()
                for m in mav.parse_buffer(data) or []:
                    if m.get_type() == "BAD_DATA" or m.get_srcComponent() != 1:
                        continue
                    boot_ms = getattr(m, "time_boot_ms", boot_ms)
                    self.messages.append((boot_ms, m))
        except OSError:
            pass
        finally:
            self.done.set()
            self.sock.close()

    def close(self) -> None:
        self.done.wait(5.0)


def _heartbeat_bytes() -> bytes:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, srcSystem=255, srcComponent=190)
    return mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)


@dataclass
class Vehicle:
    """A started vehicle: its name, MAVLink system id and the UDP ports its links answer on."""

    name: str
    sysid: int
    api_port: int
    gcs_port: int
    speed: float
    proc: subprocess.Popen
    raw_api_port: int = 0  # the vehicle's own API port (no relay in between)
    boot: BootListener | None = None  # what the API link sent unasked from boot
    log: list[str] = field(default_factory=list)
    _closers: list = field(default_factory=list)

    def url(self, link: str = "api", client: str = "pymavlink") -> str:
        """The connection string a client uses for a link ("api" or "gcs")."""
        port = self.api_port if link == "api" else self.gcs_port
        return {"pymavlink": f"udpout:127.0.0.1:{port}", "mavsdk": f"udpout://127.0.0.1:{port}",
                "mavproxy": f"udpout:127.0.0.1:{port}"}[client]

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        stop_process_group(self.proc, 10.0)
        for close in self._closers:
            close()
        self._closers.clear()


def _reader(proc: subprocess.Popen, log: list[str]) -> None:
    for line in iter(proc.stdout.readline, ""):
        log.append(line.rstrip("\n"))


def _wait_line(v: Vehicle, pattern: str, timeout_s: float) -> re.Match:
    deadline = time.monotonic() + timeout_s
    seen = 0
    while time.monotonic() < deadline:
        lines = list(v.log)
        for ln in lines[seen:]:
            m = re.search(pattern, ln)
            if m:
                return m
        seen = len(lines)
        if not v.alive() and seen == len(v.log):
            break
        time.sleep(0.05)
    v.stop()
    tail = "\n".join(v.log[-15:])
    raise RuntimeError(f"{v.name}: no line matching {pattern!r} within {timeout_s} s; output:\n{tail}")


def start_sim_bridge(speed: float = SPEED, params: dict[str, float] | None = None) -> Vehicle:
    """`hett-uav sim` on the built-in city's default map (PX4 SIH's default home is its centre)."""
    from hett_uav.citynav.cache import ensure_data

    ensure_data(progress=False)  # a city the generator has to build first is not the vehicle being slow to start
    boot = BootListener()
    cmd = [sys.executable, "-m", "hett_uav.cli", "sim", "--speedup", repr(speed), "--no-camera",
           "--api-port", str(boot.port), "--gcs-port", str(free_udp_port())]
    for k, val in (params or {}).items():
        cmd += ["--param", f"{k}={val}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)
    v = Vehicle("sim_bridge", 1, 0, 0, speed, proc, boot=boot)
    v._closers.append(boot.close)
    threading.Thread(target=_reader, args=(proc, v.log), daemon=True).start()
    _wait_line(v, r"^sim ready", 120)
    for ln in v.log:
        m = re.match(r"^mavlink-(api|gcs) udp 127\.0\.0\.1:(\d+)", ln)
        if m:
            setattr(v, f"{m.group(1)}_port", int(m.group(2)))
        m = re.search(r" sysid (\d+)", ln)
        if m:
            v.sysid = int(m.group(1))
    v.raw_api_port = v.api_port
    # its boot first, undisturbed: sim_bridge answers every peer and its target too, so what a scenario
    # asks for would reach the boot listener as well (PX4 has turned to its relay by then)
    boot.done.wait(60)
    return v


def start_px4(speed: float = SPEED, attempts: int = 3) -> Vehicle:
    """PX4 SIH (`Px4Sih`) on a free instance, both links behind relays; up to `attempts` instances tried."""
    if px4_run_script() is None:
        raise FileNotFoundError(f"PX4 SIH run script not found (set {PX4_ENV} or put shared/ beside the repo)")
    tried: set[int] = set()
    last = ""
    for _ in range(attempts):
        n = free_instance(exclude=tried)
        tried.add(n)
        try:
            boot = BootListener(px4_ports(n)["api"])  # where PX4 sends before any client writes to it
        except OSError as e:
            last = f"instance {n}: {e}"
            continue
        try:
            px4 = Px4Sih(speed=speed, instance=n)
        except RuntimeError as e:
            last = str(e)
            boot.close()
            continue
        v = Vehicle("px4", px4.sysid, 0, 0, speed, px4.proc, raw_api_port=px4.ports["api_px4"], log=px4.lines,
                    boot=boot)
        v._closers.append(px4.close)
        v._closers.append(boot.close)
        hb = _heartbeat_bytes()
        relays = []
        for attr, port in (("api_port", px4.ports["api_px4"]), ("gcs_port", px4.ports["gcs_px4"])):
            relay = UdpRelay(port)
            relay.start(hb)
            relays.append(relay)
            setattr(v, attr, relay.port)
            v._closers.insert(0, relay.close)
        if all(r.heard_vehicle.wait(15) for r in relays):
            return v
        last = f"instance {n}: a link never answered its relay (another client latched it first?)"
        v.stop()
    raise RuntimeError(f"PX4 SIH did not start on any of instances {sorted(tried)}: {last}")
