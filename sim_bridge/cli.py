"""`hett-uav sim`: run the software vehicle as its own process and print its endpoints."""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be an integer, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {value}")
    return value


def _speedup(text: str) -> float:
    if text.lower() in ("max", "inf"):
        return math.inf
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"speedup must be a number or 'max', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"speedup must be > 0, got {value}")
    return value


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param wants NAME=VALUE, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default=None, help="CityNav data root (default: the built-in synthetic city)")
    parser.add_argument("--map", default=None, help="map name (default: the data root's first map)")
    parser.add_argument("--start", default=None, metavar="X,Y,YAW_RAD",
                        help="start pose in xy_map (default: map centre at ground level, yaw 0)")
    parser.add_argument("--speedup", type=_speedup, default=1.0,
                        help="sim seconds per wall second (all rates and timeouts are sim time); 'max' = unpaced")
    parser.add_argument("--api-port", type=_port, default=14540, help="UDP port of the onboard API client (0 = off)")
    parser.add_argument("--gcs-port", type=_port, default=14550, help="UDP port of ground stations (0 = off)")
    parser.add_argument("--tcp-port", type=_port, default=None, help="also serve MAVLink over TCP on this port")
    parser.add_argument("--camera-port", type=_port, default=0, help="camera TCP port (0 = OS picks)")
    parser.add_argument("--no-camera", action="store_true", help="run without the camera endpoint")
    parser.add_argument("--seed", type=int, default=0, help="seed of wind gusts and GPS noise")
    parser.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                        help="set a vehicle parameter at boot (repeatable), e.g. SIM_WIND_SPD=3")


def run(args: argparse.Namespace) -> int:
    from sim_bridge.vehicle import SimVehicle, VehicleConfig
    from sim_bridge.world import World, parse_start

    world = World.load(args.data, args.map)
    x0, y0, yaw0 = parse_start(args.start) if args.start else (*world.centre_xy, 0.0)
    cfg = VehicleConfig(
        world=world, start_x_m=x0, start_y_m=y0, start_yaw_rad=yaw0,
        speedup=None if math.isinf(args.speedup) else args.speedup, seed=args.seed,
        api_port=args.api_port or None, gcs_port=args.gcs_port or None, tcp_port=args.tcp_port,
        camera_port=None if args.no_camera else args.camera_port, params=dict(args.param),
    )
    vehicle = SimVehicle(cfg)
    done = threading.Event()

    def _stop(signum, frame):
        done.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    vehicle.start()
    try:
        print(f"sim map {world.name} start {x0:.2f},{y0:.2f},{yaw0:.4f} speedup {args.speedup:g} seed {args.seed}")
        for line in vehicle.endpoint_lines:
            print(line)
        print("sim ready", flush=True)
        while not done.wait(0.5):
            if vehicle.error is not None:
                print(f"hett-uav sim: error: vehicle loop failed: {vehicle.error}", file=sys.stderr)
                return 1
    finally:
        vehicle.stop()
    return 0
