"""A `udpin` MAVLink link that talks to one vehicle: the first sender that proves itself, nobody else.

pymavlink's `udpin` keeps a set of every address that ever sent it a datagram and sends each message
to all of them, forever: any process on the machine that sends one byte then receives the agent's
setpoints and commands, the set grows without bound, and a burst from many source ports makes the
sender thread die with "Set changed size during iteration". `PeerLockedUdp` replaces that: it binds
the same way, but accepts the peer only from a datagram carrying an autopilot HEARTBEAT (component 1,
not a ground station) of the expected system (any, when none is given: the first autopilot heard),
validly signed when signing is on. From then on datagrams from any other address are dropped before
the parser sees them (and counted), and everything is sent to the peer only. Before the lock nothing is
sent at all. Nothing here grows with the number of senders.
"""

from __future__ import annotations

import errno
import os

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from hett_uav.wire_signing import SignatureVerifier, is_signed  # noqa: E402

mavlink = mavutil.mavlink
MAX_DATAGRAM = 65535
#: datagrams dropped in one `recv` call before it returns (keeps the receive loop responsive)
DROP_BATCH = 512


class PeerLockedUdp(mavutil.mavudp):
    """`udpin:HOST:PORT` locked to one peer (see module docstring); `peer` is its address once locked."""

    def __init__(self, device: str, target_system: int | None, verifier: SignatureVerifier | None = None,
                 source_system: int = 255, source_component: int = 0):
        super().__init__(device, input=True, source_system=source_system, source_component=source_component)
        self.target_system = target_system
        self.verifier = verifier
        self.peer: tuple[str, int] | None = None
        self.stranger_datagrams = 0  # datagrams from other addresses, dropped
        self.unproven_datagrams = 0  # datagrams before the lock that did not prove the sender
        self.sent_before_lock = 0  # messages not sent because no peer was locked yet
        self.signature_failures = 0  # vehicle heartbeats before the lock, unsigned or wrongly signed

    # what pymavlink's udpin grows: kept empty, so nothing else in mavutil can send to strangers
    @property
    def clients(self) -> set:
        return set() if self.peer is None else {self.peer}

    @clients.setter
    def clients(self, value) -> None:
        pass

    def proves_itself(self, data: bytes) -> bool:
        """True if datagram `data` carries a HEARTBEAT of the expected vehicle (signed, when signing)."""
        if len(data) < 12 or data[0] not in (mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2):
            return False
        probe = mavlink.MAVLink(None)
        probe.robust_parsing = True
        try:
            msgs = probe.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a hostile datagram must never escape the receive loop
            return False
        for m in msgs:
            if (m.get_type() != "HEARTBEAT" or m.get_srcComponent() != 1 or m.type == mavlink.MAV_TYPE_GCS
                    or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID
                    or self.target_system not in (None, m.get_srcSystem())):
                continue
            if self.verifier is None:
                return True
            if not is_signed(m) or self.verifier.verify(m._msgbuf, m.get_srcSystem(), m.get_srcComponent(),
                                                        commit=False) is not None:
                self.signature_failures += 1
                continue
            return True
        return False

    def recv(self, n=None) -> bytes:
        for _ in range(DROP_BATCH):
            try:
                data, addr = self.port.recvfrom(MAX_DATAGRAM)
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    return b""
                raise
            if self.peer is None:
                if self.proves_itself(data):
                    self.peer = addr
                    return data
                self.unproven_datagrams += 1
            elif addr == self.peer:
                return data
            else:
                self.stranger_datagrams += 1
        return b""

    def write(self, buf) -> None:
        if self.peer is None:
            self.sent_before_lock += 1
            return
        try:
            self.port.sendto(buf, self.peer)
        except OSError:
            pass

    def describe_rejects(self) -> str:
        """A short account of what was ignored, for error messages ('' if nothing)."""
        parts = []
        system = "any system" if self.target_system is None else f"system {self.target_system}"
        if self.peer is None and self.unproven_datagrams:
            parts.append(f"{self.unproven_datagrams} datagrams ignored before any sender proved itself the "
                         f"vehicle (an autopilot HEARTBEAT of {system}, component 1"
                         + (", signed with our key)" if self.verifier is not None else ")"))
        if self.stranger_datagrams:
            parts.append(f"{self.stranger_datagrams} datagrams from other senders ignored")
        return "; ".join(parts)


def open_peer_locked(url: str, target_system: int | None, verifier: SignatureVerifier | None,
                     source_system: int, source_component: int) -> PeerLockedUdp | None:
    """A PeerLockedUdp for a `udpin:HOST:PORT` (or `udp:`) URL; None for any other kind of URL."""
    for prefix in ("udpin:", "udp:"):
        if url.startswith(prefix):
            return PeerLockedUdp(url[len(prefix):], target_system, verifier, source_system, source_component)
    return None

