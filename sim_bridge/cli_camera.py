"""`hett-uav camera`: the CityNav camera for a vehicle that is not sim_bridge (PX4 SITL, say).

`--follow URL` listens to that autopilot's MAVLink stream and serves frames rendered at the pose it reports
(docs/camera-protocol.md; the same server as `hett-uav sim`'s camera), stamped with its time_boot_ms.
`--print-home` prints `LAT,LON,ALT_AMSL` of the point the autopilot should start at on this map (its
`--home`): the map centre, `--start X,Y`, or an episode's start, at the map's ground level.
"""

from __future__ import annotations

import argparse
import signal
import threading

from hett_uav.citynav.layout import episode_ref
from hett_uav.errors import HettError


def _xy(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        x, y = float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"--start wants X,Y (metres, xy_map), got {text!r}") from None
    return x, y


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--follow", default=None, metavar="URL",
                        help="MAVLink address of the autopilot to ride on, e.g. udpin:127.0.0.1:14030 (PX4 SITL's "
                             "camera link, instance 0) or udpin:127.0.0.1:14550 (its ground-station link)")
    parser.add_argument("--data", default=None, help="CityNav data root (default: the built-in synthetic city)")
    parser.add_argument("--map", default=None, help="map name (default: the data root's default map, or the episode's)")
    parser.add_argument("--camera-port", type=int, default=0, help="camera TCP port on 127.0.0.1 (0 = OS picks)")
    parser.add_argument("--print-home", action="store_true",
                        help="print LAT,LON,ALT_AMSL for the autopilot's home (PX4 SITL `run --home`) and exit")
    parser.add_argument("--start", type=_xy, default=None, metavar="X,Y",
                        help="with --print-home: the start point in xy_map (default: the map centre)")
    parser.add_argument("--episode", type=episode_ref, default=None, metavar="SPLIT:N",
                        help="with --print-home: the start of this episode (and its map); 'demo' = the data "
                             "root's demo episode, as for fly")


def _map_and_start(args) -> tuple[object, str, tuple[float, float] | None]:
    from hett_uav.citynav.cache import default_map_name, ensure_data

    root = ensure_data(args.data)
    name, start = args.map, args.start
    if args.episode is not None:
        from hett_uav.citynav.dataset import CityNavDataset

        _, _, ep = CityNavDataset(root).episode_at(*args.episode, map_name=name)
        name = ep.map_name
        start = start or tuple(ep.start_pose()[:2])
    return root, name or default_map_name(root), start


def print_home(args) -> int:
    from hett_uav.citynav.geo import MapGeo, default_anchor
    from hett_uav.citynav.layout import DataRoot
    from hett_uav.citynav.raster import map_bounds_for
    from hett_uav.errors import UnknownMapError
    from sim_bridge.follow import home_for
    from sim_bridge.world import load_anchors_of

    root, name, start = _map_and_start(args)
    bounds = map_bounds_for(DataRoot(root), name)
    if bounds is None:
        raise UnknownMapError(f"map {name!r} is in no bounds table of {root}")
    x, y = start or (0.5 * (bounds.x_min + bounds.x_max), 0.5 * (bounds.y_min + bounds.y_max))
    if not (bounds.x_min <= x <= bounds.x_max and bounds.y_min <= y <= bounds.y_max):
        raise HettError(f"start {x:g},{y:g} is outside {name} (x {bounds.x_min:g}..{bounds.x_max:g}, "
                        f"y {bounds.y_min:g}..{bounds.y_max:g})")
    geo = MapGeo(default_anchor(name, load_anchors_of(root)))
    lat, lon, alt = home_for(geo, x, y, bounds.ground_level_m)
    print(f"{lat:.8f},{lon:.8f},{alt:.2f}", flush=True)
    return 0


def run(args) -> int:
    if args.print_home:
        return print_home(args)
    if args.follow is None:
        raise HettError("pass --follow URL (the autopilot's MAVLink stream) or --print-home")
    if args.start is not None or args.episode is not None:
        raise HettError("--start and --episode go with --print-home (the camera follows wherever the vehicle is)")
    if not 0 <= args.camera_port <= 65535:
        raise HettError(f"--camera-port must be in 0..65535, got {args.camera_port}")
    from sim_bridge.follow import FollowCamera
    from sim_bridge.world import World

    world = World.load(args.data, args.map)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda signum, frame: done.set())
    signal.signal(signal.SIGINT, lambda signum, frame: done.set())
    with FollowCamera(world, args.follow, port=args.camera_port) as cam:
        host, port = cam.local_address
        print(f"camera map {world.name} following {args.follow}")
        print(f"camera tcp {host}:{port} (docs/camera-protocol.md)")
        print("camera ready", flush=True)
        announced = False
        while not done.wait(0.2):
            if not announced and cam.follower.positions_received:
                announced = True
                t, x, y, z, yaw = cam.follower.pose()[:5]
                print(f"camera following system {cam.follower.target_system}: at ({x:.1f}, {y:.1f}, {z:.1f}) "
                      f"yaw {yaw:.2f} rad, time_boot {t:.2f} s", flush=True)
        print(f"camera stats frames {cam.server.frames_served}", flush=True)
    return 0
