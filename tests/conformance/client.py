"""A pymavlink client for the differential scenarios: one link of one vehicle, messages kept in order."""

from __future__ import annotations

import math
import os
import socket
import struct
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from hett_uav import px4  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # mavutil was imported earlier without MAVLINK20=1
    mavutil.set_dialect("ardupilotmega")

RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                5: "IN_PROGRESS", 6: "CANCELLED"}
SEVERITY_NAMES = {0: "EMERGENCY", 1: "ALERT", 2: "CRITICAL", 3: "ERROR", 4: "WARNING", 5: "NOTICE", 6: "INFO",
                  7: "DEBUG"}
NAN7 = [math.nan] * 7


def mode_name(custom_mode: int) -> str:
    m = px4.by_custom_mode(custom_mode)
    return m.name if m else f"custom {custom_mode:#x}"


class Client:
    """pymavlink over `udpout:` to one vehicle link, as a ground station (255/190) that sends heartbeats."""

    def __init__(self, vehicle, link: str = "api", sysid: int = 255, heartbeat: bool = True):
        self.vehicle = vehicle
        self.target = vehicle.sysid
        self.speed = vehicle.speed
        self.conn = mavutil.mavlink_connection(vehicle.url(link), source_system=sysid, source_component=190)
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # see vehicles.RCVBUF_BYTES
        self.heartbeat = heartbeat
        self._last_hb = -1.0
        self.log: list = []  # (wall monotonic, message) in arrival order
        self.texts: list[tuple[float, str, str]] = []  # (wall, severity name, text)
        self.modes: list[str] = []  # autopilot HEARTBEAT mode names, consecutive duplicates dropped
        self.heartbeats = 0  # autopilot HEARTBEATs received
        self.armed: bool | None = None
        self.boot_s: float | None = None  # the vehicle's clock (time_boot_ms) at the latest timed message
        self._beat()

    def _beat(self) -> None:
        now = time.monotonic()
        if self.heartbeat and now - self._last_hb > 0.25:
            self._last_hb = now
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)

    def recv(self, timeout_s: float = 0.05):
        self._beat()
        m = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if m is None or m.get_type() == "BAD_DATA":
            return None
        if m.get_srcSystem() != self.target:
            return None
        now = time.monotonic()
        self.log.append((now, m))
        kind = m.get_type()
        if kind in ("GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED"):
            self.boot_s = m.time_boot_ms / 1000.0
        if kind == "STATUSTEXT":
            self.texts.append((now, SEVERITY_NAMES.get(m.severity, str(m.severity)), m.text))
        elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.heartbeats += 1
            name = mode_name(m.custom_mode)
            if not self.modes or self.modes[-1] != name:
                self.modes.append(name)
            self.armed = bool(m.base_mode & 128)
        return m

    def pump(self, wall_s: float) -> None:
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            self.recv(min(0.05, max(end - time.monotonic(), 0.001)))

    def pump_heartbeats(self, n: int, timeout_s: float = 10.0) -> bool:
        """Receive until n more autopilot HEARTBEATs have come (timeout_s sim seconds at most): a mode the vehicle
        changed to before them is in `modes` then, however late a loaded machine delivers it."""
        target = self.heartbeats + n
        deadline = time.monotonic() + self.wall_s(timeout_s) + 1.0
        while self.heartbeats < target and time.monotonic() < deadline:
            self.recv()
        return self.heartbeats >= target

    def sim_s(self, wall_s: float) -> float:
        return wall_s * self.speed

    def wall_s(self, sim_s: float) -> float:
        return sim_s / self.speed

    def wait(self, kind, cond=None, timeout_s: float = 10.0, sim: bool = True):
        """The next message of a kind (meeting cond) within timeout_s (sim seconds unless sim=False)."""
        kinds = [kind] if isinstance(kind, str) else kind
        deadline = time.monotonic() + (self.wall_s(timeout_s) if sim else timeout_s) + 1.0
        while time.monotonic() < deadline:
            m = self.recv()
            if m is not None and m.get_type() in kinds and (cond is None or cond(m)):
                return m
        return None

    def must(self, kind, cond=None, timeout_s: float = 10.0):
        m = self.wait(kind, cond, timeout_s)
        if m is None:
            raise AssertionError(f"{self.vehicle.name}: no {kind} within {timeout_s} sim s")
        return m

    def wait_heartbeat(self, timeout_s: float = 20.0):
        return self.must("HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout_s)

    def wait_mode(self, name: str, timeout_s: float = 20.0) -> bool:
        return self.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and mode_name(m.custom_mode) == name,
                         timeout_s) is not None

    def wait_disarmed(self, timeout_s: float = 60.0) -> bool:
        return self.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and not m.base_mode & 128,
                         timeout_s) is not None

    def wait_armable(self, timeout_s: float = 30.0) -> bool:
        return self.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & 0x10000000, timeout_s) is not None

    def command(self, cmd: int, *params: float, timeout_s: float = 4.0) -> str:
        """COMMAND_LONG, sent again once (confirmation 1) without an ACK; the result name, or "none"."""
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in (0, 1):
            self.conn.mav.command_long_send(self.target, 1, cmd, confirmation, *p)
            m = self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s)
            if m is not None:
                return RESULT_NAMES.get(m.result, str(m.result))
        return "none"

    def command_int(self, cmd: int, frame: int, p4, x: int, y: int, z: float, timeout_s: float = 6.0) -> str:
        self.conn.mav.command_int_send(self.target, 1, frame, cmd, 0, 0, *p4, x, y, z)
        m = self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s)
        return RESULT_NAMES.get(m.result, str(m.result)) if m else "none"

    def set_mode(self, mode: px4.Px4Mode) -> str:
        return self.command(176, *mode.do_set_mode_params())

    def setpoint_local(self, north_m: float, east_m: float, down_m: float, yaw_rad: float = 0.0) -> None:
        """SET_POSITION_TARGET_LOCAL_NED position + yaw (type_mask 2552, as MAVSDK's set_position_ned)."""
        self.conn.mav.set_position_target_local_ned_send(0, self.target, 1, 1, 2552, north_m, east_m, down_m,
                                                         0, 0, 0, 0, 0, 0, yaw_rad, 0.0)

    def param_read(self, name: str, timeout_s: float = 4.0, tries: int = 2):
        """PARAM_REQUEST_READ (asked again if unanswered); the PARAM_VALUE, or None."""
        for _ in range(tries):
            self.conn.mav.param_request_read_send(self.target, 1, name.encode(), -1)
            m = self.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout_s)
            if m is not None:
                return m
        return None

    def param_set(self, name: str, value: float, int32: bool, timeout_s: float = 3.0):
        """PARAM_SET; an INT32 goes bytewise in the float field (PX4's encoding)."""
        if int32:
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            self.conn.mav.param_set_send(self.target, 1, name.encode(), wire, 6)
        else:
            self.conn.mav.param_set_send(self.target, 1, name.encode(), value, 9)
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout_s)

    def seen_since(self, kind: str, t0: float):
        """The first message of a kind logged at or after wall time t0, or None."""
        return next((m for t, m in self.log if t >= t0 and m.get_type() == kind), None)

    def texts_since(self, t0: float) -> list[tuple[str, str]]:
        return [(sev, text) for t, sev, text in self.texts if t >= t0]

    def close(self) -> None:
        self.conn.close()


def param_int(m) -> int:
    """An INT32 PARAM_VALUE's int, read bytewise from its float field."""
    return struct.unpack("<i", struct.pack("<f", m.param_value))[0]
