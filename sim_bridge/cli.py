"""`hett-uav sim`: run the software vehicle as its own process and print its endpoints.

The signing key is read from `--signing-key-file` or $HETT_UAV_SIGNING_KEY (never from the command
line). `kill -USR1` prints a `sim stats {...}` line (what was received, accepted and dropped); one is
also printed on exit.
"""

from __future__ import annotations

import argparse
import json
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


def _positive_s(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seconds must be a number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"seconds must be > 0, got {value}")
    return value


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param wants NAME=VALUE, got {text!r}") from None


def _sysid(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"sysid must be an integer, got {text!r}") from None
    if not 1 <= value <= 250:
        raise argparse.ArgumentTypeError(f"sysid must be in 1..250, got {value}")
    return value


class _RefuseKeyOnCommandLine(argparse.Action):
    """`--signing-key SECRET` is refused (a key on the command line shows in `ps`), as `hett-uav fly` does."""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} is refused: never put a signing key on the command line; "
                     "use --signing-key-file FILE or $HETT_UAV_SIGNING_KEY")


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
    parser.add_argument("--sysid", type=_sysid, default=1, help="MAVLink system id of the vehicle (1..250)")
    parser.add_argument("--signing-key-file", default=None, metavar="PATH",
                        help="MAVLink 2 signing key: 64 hex digits or a passphrase (SHA-256, as MAVProxy's "
                             "`signing key`); default $HETT_UAV_SIGNING_KEY; the vehicle then signs what it sends")
    parser.add_argument("--signing-key", nargs="?", action=_RefuseKeyOnCommandLine, help=argparse.SUPPRESS)
    parser.add_argument("--lockstep", action="store_true",
                        help="let one client hold the clock over the camera endpoint (docs/camera-protocol.md): "
                             "sim time then advances only as far as it asks; clients that never ask see a "
                             "free-running vehicle")
    parser.add_argument("--lockstep-timeout", type=_positive_s, default=None, metavar="WALL_S",
                        help="wall seconds a lockstep hold lasts without a request before the clock runs "
                             "free again (default 30)")
    parser.add_argument("--lockstep-hold-at-boot", action="store_true",
                        help="with --lockstep: stand still at t=0 until the first lockstep request (or the "
                             "lockstep timeout), so a flight starts from the same vehicle state every time")
    parser.add_argument("--lockstep-boot-timeout", type=_positive_s, default=None, metavar="WALL_S",
                        help="with --lockstep-hold-at-boot: wall seconds the boot hold waits for the first request "
                             "(default: --lockstep-timeout; `hett-uav fly` asks for longer, as it loads its policy "
                             "while the vehicle boots)")
    parser.add_argument("--require-signing", action="store_true",
                        help="drop every unsigned or wrongly signed message (telemetry still goes out)")


FLY_PREFIX = "to fly it: "


def _a_landmark(data: str | None, map_name: str) -> str:
    """A named landmark of the map (the first by id), for an instruction that grounds as pasted."""
    try:
        from hett_uav.citynav.cache import ensure_data
        from hett_uav.citynav.formats import load_map_objects
        from hett_uav.citynav.layout import DataRoot
        from hett_uav.errors import UnknownMapError

        objects = load_map_objects(DataRoot(ensure_data(data)).objects_path, map_name)
    except (OSError, ValueError, KeyError, UnknownMapError):
        return ""
    named = sorted((o for o in objects.values() if o.name.strip()), key=lambda o: o.id)
    return named[0].name if named else ""


def fly_line(args: argparse.Namespace, map_name: str, camera: tuple[str, int] | None) -> str:
    """The `hett-uav fly --connect ...` command that flies this vehicle, ready to paste."""
    import shlex

    if not args.api_port or camera is None:
        why = "no --api-port" if not args.api_port else "no camera (--no-camera)"
        return f"{FLY_PREFIX}(not possible: {why}; fly needs the API port and the camera)"
    parts = ["hett-uav", "fly", "--connect", f"udpin:127.0.0.1:{args.api_port}",
             "--camera", f"tcp://{camera[0]}:{camera[1]}"]
    if args.data:
        parts += ["--data", str(args.data)]
    parts += ["--map", map_name]
    if not math.isinf(args.speedup) and args.speedup != 1.0:
        parts += ["--speedup", f"{args.speedup:g}"]
    if args.signing_key_file:
        parts += ["--signing-key-file", str(args.signing_key_file)]
    landmark = _a_landmark(args.data, map_name)
    parts += ["--instruction", f"fly to {landmark}" if landmark else "fly to LANDMARK"]
    return FLY_PREFIX + shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    from hett_uav.errors import EXIT_INTERNAL, EXIT_OK
    from sim_bridge.signing import load_signing_key
    from sim_bridge.vehicle import LOCKSTEP_TIMEOUT_WALL_S, SimVehicle, VehicleConfig, VehicleError
    from sim_bridge.world import World, parse_start

    key = load_signing_key(args.signing_key_file)
    if args.require_signing and key is None:
        raise VehicleError("--require-signing needs a key: --signing-key-file PATH or $HETT_UAV_SIGNING_KEY")
    world = World.load(args.data, args.map)
    x0, y0, yaw0 = parse_start(args.start) if args.start else (*world.centre_xy, 0.0)
    cfg = VehicleConfig(
        world=world, start_x_m=x0, start_y_m=y0, start_yaw_rad=yaw0,
        speedup=None if math.isinf(args.speedup) else args.speedup, seed=args.seed,
        api_port=args.api_port or None, gcs_port=args.gcs_port or None, tcp_port=args.tcp_port,
        camera_port=None if args.no_camera else args.camera_port, params=dict(args.param), sysid=args.sysid,
        signing_key=key, require_signing=args.require_signing, lockstep=args.lockstep,
        lockstep_hold_at_boot=args.lockstep_hold_at_boot, lockstep_boot_timeout_wall_s=args.lockstep_boot_timeout,
        lockstep_timeout_wall_s=args.lockstep_timeout or LOCKSTEP_TIMEOUT_WALL_S,
    )
    vehicle = SimVehicle(cfg)
    done = threading.Event()

    def _stop(signum, frame):
        done.set()

    want_stats = threading.Event()
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGUSR1, lambda signum, frame: want_stats.set())
    vehicle.start()
    try:
        signed = "required" if args.require_signing else "on" if key is not None else "off"
        print(f"sim map {world.name} start {x0:.2f},{y0:.2f},{yaw0:.4f} speedup {args.speedup:g} seed {args.seed} "
              f"sysid {args.sysid} signing {signed} lockstep {'on' if args.lockstep else 'off'}")
        for line in vehicle.endpoint_lines:
            print(line)
        print(fly_line(args, world.name, vehicle.endpoints.get("camera")))
        print("sim ready", flush=True)
        while not done.wait(0.2):
            if want_stats.is_set():
                want_stats.clear()
                print("sim stats " + json.dumps(vehicle.stats(), sort_keys=True), flush=True)
            if vehicle.error is not None:
                print(f"hett-uav sim: error: vehicle loop failed: {vehicle.error}", file=sys.stderr)
                return EXIT_INTERNAL
        print("sim stats " + json.dumps(vehicle.stats(), sort_keys=True), flush=True)
    finally:
        vehicle.stop()
    return EXIT_OK
