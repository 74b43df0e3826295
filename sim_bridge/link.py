"""MAVLink endpoints: UDP (send to a default port, answer whoever talks) and a TCP server.

A Link is one MAVLink channel of the vehicle: its own sequence numbers and its own stream table.
A UDP endpoint is one link shared by every peer that talks to it (as a PX4 MAVLink instance); each
TCP client gets a link of its own. Sockets are non-blocking and served by the vehicle's loop.
"""

from __future__ import annotations

import socket
import time

# the MAVLink 2 dialect module itself, so the vehicle speaks v2 however mavutil was configured
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.telemetry import StreamTable

PEER_TIMEOUT_WALL_S = 30.0


def _parser():
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return p


class Link:
    """One MAVLink channel: encoder (sysid/compid of the autopilot), streams, and where bytes go."""

    def __init__(self, name: str, profile: str, sysid: int, compid: int = 1):
        self.name = name
        self.mav = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.streams = StreamTable(profile)
        self.sent = 0
        self.received = 0
        self.closed = False

    def send(self, msg) -> None:
        if msg is not None and not self.closed:
            self.mav.send(msg)
            self.sent += 1

    def write(self, buf: bytes) -> None:  # the encoder's file
        raise NotImplementedError

    @property
    def has_peer(self) -> bool:
        return True


class UdpLink(Link):
    """A UDP socket that sends to a default target and to every peer that has sent to it."""

    def __init__(self, name: str, profile: str, sysid: int, bind: tuple[str, int], target: tuple[str, int] | None):
        super().__init__(name, profile, sysid)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.target = target
        self.peers: dict[tuple[str, int], list] = {}  # addr -> [parser, last_seen_wall]

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def describe(self) -> str:
        host, port = self.local_address
        tgt = f" -> udp {self.target[0]}:{self.target[1]}" if self.target else ""
        return f"mavlink-{self.name} udp {host}:{port}{tgt} (answers any peer)"

    def write(self, buf: bytes) -> None:
        now = time.monotonic()
        sent_to_target = False
        for addr, (_, seen) in list(self.peers.items()):
            if now - seen > PEER_TIMEOUT_WALL_S:
                del self.peers[addr]
                continue
            self._sendto(buf, addr)
            sent_to_target |= addr == self.target
        if self.target is not None and not sent_to_target:
            self._sendto(buf, self.target)

    def _sendto(self, buf: bytes, addr) -> None:
        try:
            self.sock.sendto(buf, addr)
        except (BlockingIOError, ConnectionRefusedError, OSError):
            pass

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> list:
        """Drain the socket; parsed messages in arrival order."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            entry = self.peers.get(addr[:2])
            if entry is None:
                entry = self.peers[addr[:2]] = [_parser(), 0.0]
            entry[1] = time.monotonic()
            msgs = entry[0].parse_buffer(data) or []
            for m in msgs:
                if m.get_type() != "BAD_DATA":
                    out.append(m)
        self.received += len(out)
        return out

    def close(self) -> None:
        self.closed = True
        self.sock.close()


class TcpClientLink(Link):
    """One accepted TCP client; slow readers lose messages rather than stall the vehicle."""

    def __init__(self, name: str, sysid: int, sock: socket.socket, addr):
        super().__init__(name, "gcs", sysid)
        self.sock = sock
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.addr = addr
        self.parser = _parser()

    def write(self, buf: bytes) -> None:
        try:
            self.sock.send(buf)
        except BlockingIOError:
            pass
        except OSError:
            self.closed = True

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> list:
        out = []
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.closed = True
                break
            if not data:
                self.closed = True
                break
            out.extend(m for m in (self.parser.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")
        self.received += len(out)
        return out

    def close(self) -> None:
        self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass


class TcpServer:
    """Accepts MAVLink TCP clients (as PX4 SITL's TCP port)."""

    def __init__(self, bind: tuple[str, int], sysid: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(bind)
        self.sock.listen(8)
        self.sock.setblocking(False)
        self.sysid = sysid
        self._n = 0

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def describe(self) -> str:
        host, port = self.local_address
        return f"mavlink-tcp tcp {host}:{port} (server, one link per client)"

    def fileno(self) -> int:
        return self.sock.fileno()

    def accept(self) -> TcpClientLink | None:
        try:
            conn, addr = self.sock.accept()
        except (BlockingIOError, InterruptedError, OSError):
            return None
        self._n += 1
        return TcpClientLink(f"tcp{self._n}", self.sysid, conn, addr)

    def close(self) -> None:
        self.sock.close()
