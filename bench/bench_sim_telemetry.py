"""Telemetry rates achieved against those asked for (with jitter), and the vehicle's CPU use.

Runs the vehicle in a child process (real time, no camera), asks rates with SET_MESSAGE_INTERVAL from
a pymavlink client, and prints per message: asked Hz, achieved Hz (by arrival), inter-arrival jitter
(std and p99 of |dt - 1/rate| in ms), and the child's CPU use (% of one core) for the default onboard
profile and with 50 Hz on the main streams.

    /work/venv/bin/python bench/bench_sim_telemetry.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import statistics
import time
from itertools import pairwise

os.environ.setdefault("MAVLINK20", "1")

ASKED_HZ = {"ATTITUDE": 50.0, "GLOBAL_POSITION_INT": 50.0, "LOCAL_POSITION_NED": 30.0, "VFR_HUD": 10.0,
            "GPS_RAW_INT": 5.0, "SYS_STATUS": 2.0, "HEARTBEAT": 1.0}
IDS = {"ATTITUDE": 30, "GLOBAL_POSITION_INT": 33, "LOCAL_POSITION_NED": 32, "VFR_HUD": 74, "GPS_RAW_INT": 24,
       "SYS_STATUS": 1, "HEARTBEAT": 0}


def _vehicle(port: int, stop) -> None:
    from sim_bridge.vehicle import SimVehicle, VehicleConfig
    from sim_bridge.world import World

    world = World.flat("birmingham_block_0", -200, -200, 200, 200, 10.0)
    with SimVehicle(VehicleConfig(world=world, speedup=1.0, api_port=port, gcs_port=None)):
        stop.wait()


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _measure(conn, seconds: float, pid: int) -> tuple[dict[str, list[float]], float]:
    arrivals: dict[str, list[float]] = {k: [] for k in ASKED_HZ}
    while conn.recv_match(blocking=False) is not None:
        pass  # drop the backlog, so only messages sent inside the window count
    cpu0, wall0 = _cpu_s(pid), time.monotonic()
    while time.monotonic() - wall0 < seconds:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is not None and m.get_type() in arrivals:
            if m.get_type() != "HEARTBEAT" or m.get_srcComponent() == 1:
                arrivals[m.get_type()].append(time.monotonic())
    return arrivals, 100.0 * (_cpu_s(pid) - cpu0) / (time.monotonic() - wall0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    from pymavlink import mavutil

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    stop = mp.Event()
    proc = mp.Process(target=_vehicle, args=(port, stop), daemon=True)
    proc.start()
    try:
        conn.wait_heartbeat(timeout=20)
        time.sleep(1.0)
        _, cpu_default = _measure(conn, args.seconds / 2, proc.pid)
        for name, hz in ASKED_HZ.items():
            conn.mav.command_long_send(1, 1, 511, 0, IDS[name], 1e6 / hz, 0, 0, 0, 0, 0)
            conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
        time.sleep(0.5)
        arrivals, cpu_50 = _measure(conn, args.seconds, proc.pid)
    finally:
        stop.set()
        proc.join(timeout=10)
        conn.close()
    print(f"telemetry over loopback UDP, real time, {args.seconds:.0f} s window")
    print(f"{'message':22s} {'asked Hz':>9s} {'got Hz':>8s} {'jitter std ms':>14s} {'p99 |err| ms':>13s}")
    for name, hz in ASKED_HZ.items():
        t = arrivals[name]
        if len(t) < 3:
            print(f"{name:22s} {hz:9.1f} {'-':>8s}")
            continue
        got = (len(t) - 1) / (t[-1] - t[0])
        dts = [b - a for a, b in pairwise(t)]
        errs = sorted(abs(d - 1.0 / hz) * 1000 for d in dts)
        p99 = errs[min(len(errs) - 1, int(0.99 * len(errs)))]
        print(f"{name:22s} {hz:9.1f} {got:8.2f} {statistics.pstdev(dts) * 1000:14.2f} {p99:13.2f}")
    print(f"vehicle CPU, default onboard profile: {cpu_default:.1f} % of one core")
    print(f"vehicle CPU, with the rates above (50 Hz position/attitude): {cpu_50:.1f} % of one core")


if __name__ == "__main__":
    main()
