"""A camera for an external vehicle: the CityNav view at the pose another autopilot (PX4 SITL) reports.

`PoseFollower` listens to the autopilot's MAVLink stream (GLOBAL_POSITION_INT for the position, ATTITUDE
for the heading), asks for both at `STREAM_HZ` with MAV_CMD_SET_MESSAGE_INTERVAL, and georeferences them
with the map's anchor (`hett_uav.citynav.geo.MapGeo`). `FollowCamera` serves frames rendered there with
sim_bridge's own `CameraServer` (same protocol, docs/camera-protocol.md), stamped with the position's
`time_boot_ms`: the autopilot's clock, which the agent's freshness checks compare against.

The follower introduces itself as a camera (MAV_COMP_ID_CAMERA, MAV_TYPE_CAMERA) of the vehicle it
follows, and locks on the first autopilot whose HEARTBEAT it hears.
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from hett_uav.citynav.geo import GeoAnchor, MapGeo, heading_to_yaw  # noqa: E402
from hett_uav.errors import HettError  # noqa: E402
from sim_bridge.camera import CameraServer  # noqa: E402

mavlink = mavutil.mavlink

#: The rate asked for each of GLOBAL_POSITION_INT and ATTITUDE (Hz of the autopilot's time).
STREAM_HZ = 50.0
#: Ask again (until the autopilot ACKs) this often, wall seconds.
REQUEST_PERIOD_WALL_S = 2.0


class FollowError(HettError):
    """The external vehicle's link cannot be opened, or it has reported no pose yet."""


def home_for(geo: MapGeo, x_m: float, y_m: float, ground_level_m: float) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_amsl_m) of a map point on the ground: where an external autopilot's home goes
    (PX4 SITL's `--home`) so that it starts there on this map."""
    return geo.xy_to_wgs84(x_m, y_m, ground_level_m)


class PoseFollower:
    """The latest pose an autopilot reports over `url` (any mavutil address, e.g. `udpin:127.0.0.1:14030`)."""

    def __init__(self, url: str, geo: MapGeo, stream_hz: float = STREAM_HZ):
        self.url, self.geo, self.stream_hz = url, geo, float(stream_hz)
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=1, source_component=mavlink.MAV_COMP_ID_CAMERA,
                                                   autoreconnect=True)
        except Exception as exc:  # mavutil raises bare OSError/ValueError on bad URLs
            raise FollowError(f"cannot open MAVLink link {url!r}: {exc}") from None
        self.target_system: int | None = None
        self._lock = threading.Lock()
        self._position = None  # GLOBAL_POSITION_INT
        self._attitude = None  # ATTITUDE
        self._acked: set[int] = set()
        self.positions_received = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="follow-rx", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = next_request = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.target_system is not None and now >= next_hb:
                next_hb = now + 1.0
                self._try_send(self.conn.mav.heartbeat_send, mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID,
                               0, 0, mavlink.MAV_STATE_ACTIVE)
            if self.target_system is not None and now >= next_request:
                next_request = now + REQUEST_PERIOD_WALL_S
                self._request_streams()
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, struct.error):
                continue
            if msg is not None:
                self._handle(msg)

    def _try_send(self, fn, *args) -> None:
        try:
            fn(*args)
        except OSError:
            pass  # udpin has no peer until the autopilot's first packet

    def _request_streams(self) -> None:
        for msg_id in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE):
            if msg_id not in self._acked:
                self._try_send(self.conn.mav.command_long_send, self.target_system, 1,
                               mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(msg_id), 1e6 / self.stream_hz,
                               0, 0, 0, 0, 0)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if self.target_system is None:
            if kind != "HEARTBEAT" or msg.get_srcComponent() != 1 or msg.type == mavlink.MAV_TYPE_GCS \
                    or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            self.target_system = msg.get_srcSystem()
            self.conn.mav.srcSystem = self.target_system  # a camera of that vehicle
        if msg.get_srcSystem() != self.target_system or msg.get_srcComponent() != 1:
            return
        with self._lock:
            if kind == "GLOBAL_POSITION_INT":
                self._position = msg
                self.positions_received += 1
            elif kind == "ATTITUDE":
                self._attitude = msg
            elif kind == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL \
                    and msg.result == mavlink.MAV_RESULT_ACCEPTED:
                # an ACK does not name its message: the requests go out in order, so do the ACKs
                pending = [m for m in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE)
                           if m not in self._acked]
                if pending:
                    self._acked.add(pending[0])

    def pose(self) -> tuple[float, float, float, float, float, float, float, float]:
        """(capture_time_s, x_m, y_m, z_m, yaw_rad, lat_deg, lon_deg, alt_amsl_m) as the camera protocol
        wants it: the latest reported position, stamped with its time_boot_ms (the autopilot's clock)."""
        with self._lock:
            g, a = self._position, self._attitude
        if g is None:
            raise FollowError(f"no GLOBAL_POSITION_INT from an autopilot on {self.url} yet")
        lat, lon, alt = g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3
        if a is not None:
            heading = float(a.yaw)
        elif g.hdg != 65535:
            heading = math.radians(g.hdg / 100.0)
        else:
            raise FollowError(f"no ATTITUDE (and no heading in GLOBAL_POSITION_INT) on {self.url} yet")
        x, y, z = self.geo.wgs84_to_xy(lat, lon, alt)
        return (g.time_boot_ms / 1000.0, x, y, z, heading_to_yaw(heading), lat, lon, alt)

    def wait_pose(self, timeout_s: float) -> tuple:
        """The first pose, waiting up to `timeout_s` wall seconds; FollowError naming what is missing."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.pose()
            except FollowError:
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            self.conn.close()
        except OSError:
            pass


class FollowCamera:
    """A CameraServer whose poses come from a `PoseFollower` (a camera riding an external vehicle)."""

    def __init__(self, world, follow_url: str, anchor: GeoAnchor | None = None, host: str = "127.0.0.1",
                 port: int = 0):
        geo = MapGeo(anchor) if anchor is not None else world.geo
        self.follower = PoseFollower(follow_url, geo)
        try:
            self.server = CameraServer(world.renderer(), self.follower.pose, host, port)
        except BaseException:
            self.follower.close()
            raise

    @property
    def local_address(self) -> tuple[str, int]:
        return self.server.local_address

    def start(self) -> FollowCamera:
        self.server.start()
        return self

    def close(self) -> None:
        self.server.stop()
        self.follower.close()

    def __enter__(self) -> FollowCamera:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
