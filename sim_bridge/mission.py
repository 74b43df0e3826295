"""Missions: the stored plan, the MAVLink mission protocol (upload/download/clear) and its items.

The protocol follows the MAVLink mission microservice as MAVSDK, QGroundControl and MAVProxy use it:
MISSION_COUNT, then a request for every item, MISSION_ACK at the end. As PX4, a link is asked with
MISSION_REQUEST until its client has sent a MISSION_ITEM_INT / MISSION_REQUEST_INT, then with
MISSION_REQUEST_INT (a client that ACKs a request kind as UNSUPPORTED is asked in the other, as
MAVSDK needs); MISSION_ITEM (float lat/lon) is accepted as well as MISSION_ITEM_INT. Only mission type 0
holds items; fence and rally plans read back as empty and their uploads are refused. Retransmissions of a
lost item request are timed on the wall clock (they concern the link, not the vehicle: a client's own
timeouts are wall time).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178

NAV_COMMANDS = {MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TIME,
                MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF}
SUPPORTED_COMMANDS = NAV_COMMANDS | {MAV_CMD_DO_CHANGE_SPEED}

FRAME_GLOBAL = 0
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
GLOBAL_FRAMES = {FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT}
RELATIVE_FRAMES = {FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT}

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_ERROR = 1
MAV_MISSION_UNSUPPORTED_FRAME = 2
MAV_MISSION_UNSUPPORTED = 3
MAV_MISSION_NO_SPACE = 4
MAV_MISSION_INVALID_PARAM1 = 5
MAV_MISSION_INVALID_PARAM5_X = 9
MAV_MISSION_INVALID_PARAM6_Y = 10
MAV_MISSION_INVALID_PARAM7 = 11
MAV_MISSION_INVALID_SEQUENCE = 13
MAV_MISSION_DENIED = 14
MAV_MISSION_OPERATION_CANCELLED = 15

MAX_ITEMS = 2000
MAX_ALT_M = 1.0e5
REQUEST_RETRY_WALL_S = 0.5
REQUEST_RETRIES = 5


@dataclass(frozen=True)
class MissionItem:
    """One item as stored: lat/lon in degrees (x1e7 ints on the wire), altitude in the item's frame."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    autocontinue: int = 1

    def problem(self) -> tuple[int, str] | None:
        """(MAV_MISSION_RESULT, why) if the vehicle cannot fly this item, else None.

        Besides unsupported commands and frames: a navigation item needs a finite altitude within
        MAX_ALT_M, a position on the globe, and finite (or NaN = default) hold time and radius.
        """
        if self.command not in SUPPORTED_COMMANDS:
            return MAV_MISSION_UNSUPPORTED, f"item {self.seq}: command {self.command} not supported"
        if self.command in NAV_COMMANDS and self.command != MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if not (math.isfinite(self.alt_m) and abs(self.alt_m) <= MAX_ALT_M):
                return MAV_MISSION_INVALID_PARAM7, f"item {self.seq}: altitude {self.alt_m} not usable"
            if math.isfinite(self.lat_deg) and not -90.0 <= self.lat_deg <= 90.0:
                return MAV_MISSION_INVALID_PARAM5_X, f"item {self.seq}: latitude {self.lat_deg} off the globe"
            if math.isfinite(self.lon_deg) and not -180.0 <= self.lon_deg <= 180.0:
                return MAV_MISSION_INVALID_PARAM6_Y, f"item {self.seq}: longitude {self.lon_deg} off the globe"
            if math.isinf(self.param1) or math.isinf(self.param2):
                return MAV_MISSION_INVALID_PARAM1, f"item {self.seq}: infinite hold time or radius"
        if self.command in NAV_COMMANDS and self.command != MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if self.frame not in GLOBAL_FRAMES:
                return MAV_MISSION_UNSUPPORTED_FRAME, f"item {self.seq}: frame {self.frame} not supported"
            needs_pos = self.command not in (MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_LAND)
            if needs_pos and not (math.isfinite(self.lat_deg) and math.isfinite(self.lon_deg)):
                return MAV_MISSION_ERROR, f"item {self.seq}: no position"
        return None


def item_from_message(msg) -> MissionItem:
    """MISSION_ITEM_INT or MISSION_ITEM -> MissionItem."""
    if msg.get_type() == "MISSION_ITEM_INT":
        lat, lon = msg.x / 1e7, msg.y / 1e7
    else:
        lat, lon = float(msg.x), float(msg.y)
    if msg.command in (MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_LAND) and msg.x == 0 and msg.y == 0:
        lat = lon = math.nan
    return MissionItem(msg.seq, msg.frame, msg.command, msg.param1, msg.param2, msg.param3, msg.param4,
                       lat, lon, float(msg.z), msg.autocontinue)


class MissionStore:
    """The mission plan, and the index of the item being flown."""

    def __init__(self):
        self.items: list[MissionItem] = []
        self.current_seq = 0
        self.version = 0

    def replace(self, items: list[MissionItem]) -> None:
        self.items = list(items)
        self.current_seq = 0
        self.version += 1

    def clear(self) -> None:
        self.replace([])


_INT_KINDS = {"MISSION_ITEM_INT": True, "MISSION_REQUEST_INT": True, "MISSION_ITEM": False, "MISSION_REQUEST": False}


class _Upload:
    def __init__(self, link, sysid: int, compid: int, count: int, mission_type: int):
        self.link, self.sysid, self.compid = link, sysid, compid
        self.count, self.mission_type = count, mission_type
        self.items: list[MissionItem] = []
        self.last_request_wall = 0.0
        self.retries = 0


class MissionProtocol:
    """Answers mission-protocol messages on any link; one upload at a time, as PX4."""

    def __init__(self, store: MissionStore, on_changed, can_replace, announce):
        self.store = store
        self._on_changed = on_changed      # called after a new plan is in place
        self._can_replace = can_replace    # () -> str | None: why an upload is refused now
        self._announce = announce          # (severity, text)
        self._upload: _Upload | None = None

    def handle(self, msg, link) -> bool:
        """Handle one message if it belongs to the mission protocol; True if it did."""
        kind = msg.get_type()
        handler = {
            "MISSION_COUNT": self._count,
            "MISSION_ITEM_INT": self._item,
            "MISSION_ITEM": self._item,
            "MISSION_REQUEST_LIST": self._request_list,
            "MISSION_REQUEST_INT": self._request,
            "MISSION_REQUEST": self._request,
            "MISSION_CLEAR_ALL": self._clear,
            "MISSION_ACK": self._client_ack,
        }.get(kind)
        if handler is None:
            return False
        if kind in _INT_KINDS:  # PX4: a link speaks MISSION_*_INT once its client has used it
            link.mission_int_mode = _INT_KINDS[kind]
        handler(msg, link)
        return True

    def poll(self) -> None:
        """Re-request the awaited item if the client went quiet; give up after a few tries."""
        up = self._upload
        if up is None or time.monotonic() - up.last_request_wall < REQUEST_RETRY_WALL_S:
            return
        if up.retries >= REQUEST_RETRIES:
            self._ack(up.link, up.sysid, up.compid, MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            self._upload = None
            self._announce(4, "Mission upload timed out")
            return
        up.retries += 1
        self._send_request(up)

    def _ack(self, link, sysid, compid, result, mission_type=0):
        link.send(link.mav.mission_ack_encode(sysid, compid, result, mission_type))

    def _send_request(self, up: _Upload):
        up.last_request_wall = time.monotonic()
        encode = up.link.mav.mission_request_int_encode if getattr(up.link, "mission_int_mode", False) \
            else up.link.mav.mission_request_encode
        up.link.send(encode(up.sysid, up.compid, len(up.items), up.mission_type))

    def _count(self, msg, link):
        mission_type = getattr(msg, "mission_type", 0)
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if mission_type != 0:
            if msg.count == 0:
                self._ack(link, sysid, compid, MAV_MISSION_ACCEPTED, mission_type)
            else:
                self._ack(link, sysid, compid, MAV_MISSION_UNSUPPORTED, mission_type)
            return
        up = self._upload
        busy = up is not None and up.link is not link and time.monotonic() - up.last_request_wall < 2.0
        why = "another upload in progress" if busy else self._can_replace()
        if why:
            self._announce(4, f"Mission upload refused: {why}")
            self._ack(link, sysid, compid, MAV_MISSION_DENIED, mission_type)
            return
        if msg.count > MAX_ITEMS:
            self._ack(link, sysid, compid, MAV_MISSION_NO_SPACE, mission_type)
            return
        if msg.count == 0:
            self._upload = None
            self.store.clear()
            self._on_changed()
            self._ack(link, sysid, compid, MAV_MISSION_ACCEPTED, mission_type)
            return
        self._upload = _Upload(link, sysid, compid, msg.count, mission_type)
        self._send_request(self._upload)

    def _item(self, msg, link):
        up = self._upload
        if up is None or link is not up.link or getattr(msg, "mission_type", 0) != up.mission_type:
            return
        if msg.seq != len(up.items):
            if msg.seq < len(up.items):
                return  # a duplicate of an item already stored
            self._ack(link, up.sysid, up.compid, MAV_MISSION_INVALID_SEQUENCE, up.mission_type)
            self._upload = None
            return
        item = item_from_message(msg)
        bad = item.problem()
        if bad is not None:
            self._announce(4, f"Mission rejected: {bad[1]}")
            self._ack(link, up.sysid, up.compid, bad[0], up.mission_type)
            self._upload = None
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._send_request(up)
            return
        self._upload = None
        self.store.replace(up.items)
        self._on_changed()
        self._ack(link, up.sysid, up.compid, MAV_MISSION_ACCEPTED, up.mission_type)

    def _client_ack(self, msg, link):
        """A client that cannot read this request kind ACKs UNSUPPORTED: ask again in the other (PX4)."""
        up = self._upload
        if up is not None and link is up.link and msg.type == MAV_MISSION_UNSUPPORTED:
            link.mission_int_mode = not getattr(link, "mission_int_mode", False)
            self._send_request(up)

    def _request_list(self, msg, link):
        mission_type = getattr(msg, "mission_type", 0)
        count = len(self.store.items) if mission_type == 0 else 0
        link.send(link.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), count, mission_type))

    def _request(self, msg, link):
        mission_type = getattr(msg, "mission_type", 0)
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if mission_type != 0 or not 0 <= msg.seq < len(self.store.items):
            self._ack(link, sysid, compid, MAV_MISSION_INVALID_SEQUENCE, mission_type)
            return
        it = self.store.items[msg.seq]
        current = 1 if msg.seq == self.store.current_seq else 0
        if msg.get_type() == "MISSION_REQUEST_INT":
            lat = 0 if math.isnan(it.lat_deg) else int(round(it.lat_deg * 1e7))
            lon = 0 if math.isnan(it.lon_deg) else int(round(it.lon_deg * 1e7))
            out = link.mav.mission_item_int_encode(sysid, compid, it.seq, it.frame, it.command, current,
                                                   it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                   lat, lon, it.alt_m, 0)
        else:
            lat = 0.0 if math.isnan(it.lat_deg) else it.lat_deg
            lon = 0.0 if math.isnan(it.lon_deg) else it.lon_deg
            out = link.mav.mission_item_encode(sysid, compid, it.seq, it.frame, it.command, current,
                                               it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                               lat, lon, it.alt_m, 0)
        link.send(out)

    def _clear(self, msg, link):
        mission_type = getattr(msg, "mission_type", 0)
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if mission_type == 0:
            why = self._can_replace()
            if why:
                self._ack(link, sysid, compid, MAV_MISSION_DENIED, mission_type)
                return
            self.store.clear()
            self._on_changed()
        self._ack(link, sysid, compid, MAV_MISSION_ACCEPTED, mission_type)
