"""Camera capture-to-delivery latency over the local TCP endpoint, against the bare render time.

Starts the vehicle in-process (real time) on a full-size synthetic block (or --data/--map), hovering at
ground + 50 m, and times N `CameraClient.capture()` calls from request to a decoded frame.

    /work/venv/bin/python bench/bench_sim_camera.py [--frames 200] [--map NAME (built-in city) / --data ROOT]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--data", default=None)
    ap.add_argument("--map", default=None)
    args = ap.parse_args()
    from hett_uav.onboard.camera import CameraClient
    from sim_bridge.vehicle import SimVehicle, VehicleConfig
    from sim_bridge.world import World

    world = World.load(args.data, args.map) if (args.data or args.map) else World.synthetic()
    cfg = VehicleConfig(world=world, speedup=5.0, api_port=None, gcs_port=None, camera_port=0,
                        params={"MIS_TAKEOFF_ALT": 50.0})
    with SimVehicle(cfg) as v:
        v.wait_sim(1.5)
        with v.lock:
            v.commander.arm()
            v.commander.command(22, [math.nan] * 7)
        v.wait_sim(25.0)
        renderer = world.renderer()
        t, x, y, z, yaw = v.true_pose()[:5]
        render_ms = []
        for _ in range(min(args.frames, 50)):
            t0 = time.perf_counter()
            renderer.render(x, y, z, yaw)
            render_ms.append((time.perf_counter() - t0) * 1000)
        lat_ms, stale_ms = [], []
        with CameraClient(*v.endpoints["camera"]) as cam:
            cam.capture()
            for _ in range(args.frames):
                t0 = time.perf_counter()
                f = cam.capture(timeout_s=10)
                lat_ms.append((time.perf_counter() - t0) * 1000)
                stale_ms.append((v.clock.now_s - f.capture_time_s) * 1000 / cfg.speedup)
    print(f"camera frames: {args.frames}, altitude {z - world.ground_level_m:.1f} m above ground")
    print(f"render only:            mean {statistics.mean(render_ms):6.2f} ms  p50 {_pct(render_ms, .5):6.2f}  "
          f"p95 {_pct(render_ms, .95):6.2f}")
    print(f"capture-to-delivery:    mean {statistics.mean(lat_ms):6.2f} ms  p50 {_pct(lat_ms, .5):6.2f}  "
          f"p95 {_pct(lat_ms, .95):6.2f}  max {max(lat_ms):6.2f}")
    print(f"frame age on delivery:  mean {statistics.mean(stale_ms):6.2f} ms wall (sim clock now - capture time)")


if __name__ == "__main__":
    main()
