"""Highest sustained speedup (sim s per wall s) with the camera on, and without it.

The vehicle runs unpaced (`speedup=None`) in a child process on a full-size synthetic block (or a
real map with --data/--map), flying a goto back and forth, while this process streams its API
telemetry over UDP and, with the camera on, captures frames back to back. Prints the achieved ratio.

    /work/venv/bin/python bench/bench_sim_speedup.py [--seconds 10] [--data ROOT --map NAME]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _vehicle(port: int, camera: bool, data, map_name, out, stop) -> None:
    import math

    from sim_bridge.vehicle import SimVehicle, VehicleConfig
    from sim_bridge.world import World

    world = World.load(data, map_name) if (data or map_name) else World.synthetic()
    v = SimVehicle(VehicleConfig(world=world, speedup=None, api_port=port, gcs_port=None,
                                 camera_port=0 if camera else None, params={"MIS_TAKEOFF_ALT": 50.0}))
    v.start()
    out.put(v.endpoints.get("camera"))
    c = v.commander
    v.wait_sim(1.5)
    with v.lock:
        c.arm()
        c.command(22, [math.nan] * 7)
    v.wait_sim(30.0)
    cx, cy = world.centre_xy
    t0_sim, t0_wall, leg = v.clock.now_s, time.monotonic(), 0
    while not stop.is_set():
        leg += 1
        lat, lon, alt = world.geo.xy_to_wgs84(cx + (60 if leg % 2 else -60), cy, world.ground_level_m + 50)
        with v.lock:
            c.command(192, [-1, 1, 0, math.nan, lat, lon, alt])
        v.wait_sim(5.0, timeout_wall_s=120)
    out.put((v.clock.now_s - t0_sim) / (time.monotonic() - t0_wall))
    v.stop()


def run(seconds: float, camera: bool, data, map_name) -> tuple[float, int, int]:
    from pymavlink import mavutil

    from hett_uav.onboard.camera import CameraClient

    port = _free_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    out, stop = mp.Queue(), mp.Event()
    proc = mp.Process(target=_vehicle, args=(port, camera, data, map_name, out, stop), daemon=True)
    proc.start()
    cam_addr = out.get(timeout=120)
    frames = msgs = 0
    try:
        conn.wait_heartbeat(timeout=60)
        time.sleep(2.0)
        client = CameraClient(*cam_addr) if camera else None
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if client is not None:
                client.capture(timeout_s=10)
                frames += 1
            while conn.recv_match(blocking=False) is not None:
                msgs += 1
            if client is None:
                time.sleep(0.005)
        if client is not None:
            client.close()
        stop.set()
        ratio = out.get(timeout=60)
    finally:
        stop.set()
        proc.join(timeout=30)
        conn.close()
    return ratio, frames, msgs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--data", default=None)
    ap.add_argument("--map", default=None)
    args = ap.parse_args()
    for camera in (False, True):
        ratio, frames, msgs = run(args.seconds, camera, args.data, args.map)
        label = "camera on (back-to-back captures)" if camera else "camera off"
        extra = f", {frames / args.seconds:.1f} frames/s wall" if camera else ""
        print(f"sustained speedup, {label}: {ratio:.1f}x real time "
              f"({msgs / args.seconds:.0f} MAVLink msgs/s wall received{extra})")


if __name__ == "__main__":
    main()
