"""Setpoint stream while the network runs: rate, jitter and decision-to-setpoint latency.

The streamer sends SET_POSITION_TARGET_LOCAL_NED over loopback UDP (a real MavlinkVehicle link) to a
receiver thread that timestamps arrivals, while the main thread runs HETT inference back to back (a
randomly initialised CPU model of the default size: the timing, not the weights, matters here). Every
`--decision-every` wall seconds the latest decision becomes a new target (as the agent does once the
vehicle reached a step); latency = first arrival of that target at the receiver minus the moment it was
set. A new target is sent at once, so intervals around a decision are shorter than the period.

    python bench/bench_onboard_setpoints.py [--seconds 10] [--rate 20] [--speedup 1] [--decision-every 0.5]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import threading
import time
from itertools import pairwise

os.environ.setdefault("MAVLINK20", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=20.0, help="setpoint rate, Hz of sim time")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--decision-every", type=float, default=0.5, help="wall seconds between new targets")
    ap.add_argument("--switch-interval-ms", type=float, default=1.0,
                    help="sys.setswitchinterval, as hett-uav fly sets it (Python's default is 5 ms)")
    ap.add_argument("--no-network", action="store_true", help="idle main thread instead of HETT inference")
    args = ap.parse_args()
    import sys

    sys.setswitchinterval(args.switch_interval_ms / 1000.0)

    import numpy as np
    import torch
    from pymavlink import mavutil

    from hett_uav.citynav.geo import GeoAnchor, MapGeo
    from hett_uav.onboard.link import MavlinkVehicle
    from hett_uav.onboard.safety import SafetyLimits
    from hett_uav.onboard.setpoints import SetpointStreamer

    torch.set_num_threads(1)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    port = rx.getsockname()[1]
    arrivals: list[tuple[float, float]] = []  # (wall time, north_m)
    stop = threading.Event()

    def receive():
        parser = mavutil.mavlink.MAVLink(None)
        while not stop.is_set():
            try:
                data = rx.recv(65535)
            except TimeoutError:
                continue
            now = time.monotonic()
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    arrivals.append((now, m.x))

    threading.Thread(target=receive, daemon=True).start()
    vehicle = MavlinkVehicle(f"udpout:127.0.0.1:{port}", speedup=args.speedup)
    geo = MapGeo(GeoAnchor(52.4775, -1.9020, 0.0))
    limits = SafetyLimits(-1000, -1000, 1000, 1000, 0, 200)
    home = geo.xy_to_wgs84(0.0, 0.0, 0.0)
    streamer = SetpointStreamer(vehicle, limits, geo, home, rate_hz=args.rate)
    streamer.set_target(0.0, 0.0, 50.0, 0.0)

    policy = None
    if not args.no_network:
        from hett_uav.citynav.navmap import NavFrame
        from hett_uav.policy.model import HettConfig, HettModel
        from hett_uav.policy.policy import Policy, PolicyConfig
        from hett_uav.policy.text import Vocabulary

        torch.manual_seed(0)
        vocab = Vocabulary.build(["fly to the tall white building"])
        policy = Policy(HettModel(HettConfig(), vocab), PolicyConfig(stop_threshold=1.0, max_steps=10**6))
        policy.reset("fly to the tall white building", [[(10, 10), (40, 10), (40, 40), (10, 40)]],
                     frame=NavFrame(-205.0, 205.0, 0.0))

        class Obs:
            rgb = np.zeros((224, 224, 3), np.uint8)
            depth_m = np.full((256, 256), 50.0, np.float32)

    streamer.start()
    decided: list[tuple[float, float]] = []  # (wall time the decision returned, the north_m it set)
    think = []
    t_end = time.monotonic() + args.seconds
    next_decision = time.monotonic() + args.decision_every
    k = 0
    while time.monotonic() < t_end:
        t0 = time.monotonic()
        if policy is not None:
            policy.step(Obs(), (0.0, 0.0, 50.0, 0.0))
        else:
            time.sleep(0.02)
        think.append(time.monotonic() - t0)
        if time.monotonic() >= next_decision:
            next_decision += args.decision_every
            k += 1
            north = float(k % 500) + 0.25  # a north offset the receiver can recognise
            t_set = time.monotonic()
            streamer.set_target(0.0, north, 50.0, 0.0)
            decided.append((t_set, streamer.target.setpoint.north_m))
    streamer.stop()
    time.sleep(0.3)
    stop.set()
    vehicle.close()

    times = [t for t, _ in arrivals]
    gaps = [b - a for a, b in pairwise(times)]
    expected = 1.0 / (args.rate * args.speedup)
    lat = []
    j = 0
    for t_set, north in decided:
        while j < len(arrivals) and arrivals[j][0] < t_set:
            j += 1
        for tt, n in arrivals[j:]:
            if abs(n - north) < 1e-3:
                lat.append(tt - t_set)
                break
    span = times[-1] - times[0]
    print(f"GIL switch interval {args.switch_interval_ms:g} ms")
    print(f"inference calls: {len(think)} ({'HETT CPU model, random weights' if policy else 'idle'}), "
          f"think median {1e3 * statistics.median(think):.1f} ms, max {1e3 * max(think):.1f} ms")
    print(f"setpoints received: {len(times)} in {span:.2f} s = {(len(times) - 1) / span:.2f} Hz wall "
          f"(target {args.rate * args.speedup:g} Hz wall = {args.rate:g} Hz sim x {args.speedup:g})")
    print(f"interval: mean {1e3 * statistics.mean(gaps):.2f} ms (expected {1e3 * expected:.2f}), "
          f"jitter (std) {1e3 * statistics.pstdev(gaps):.2f} ms, "
          f"p99 {1e3 * sorted(gaps)[int(0.99 * len(gaps))]:.2f} ms, "
          f"max {1e3 * max(gaps):.2f} ms")
    if lat:
        lat.sort()
        print(f"decision-to-setpoint latency (set_target -> first arrival on the wire): median "
              f"{1e3 * lat[len(lat) // 2]:.2f} ms, p95 {1e3 * lat[int(0.95 * (len(lat) - 1))]:.2f} ms, "
              f"max {1e3 * lat[-1]:.2f} ms over {len(lat)} new targets")


if __name__ == "__main__":
    main()
