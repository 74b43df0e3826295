"""MAVLink endpoints: UDP (send to a default port, answer whoever talks) and a TCP server.

A Link is one MAVLink channel of the vehicle: its own sequence numbers and its own stream table.
A UDP endpoint is one link shared by every peer that talks to it (as a PX4 MAVLink instance); each
TCP client gets a link of its own. Sockets are non-blocking and served by the vehicle's loop.

Hostile input is bounded here: a read takes at most a fixed number of datagrams (or TCP chunks), so a
flood cannot starve the vehicle's step; each UDP datagram is parsed on its own (a truncated frame
cannot swallow the next datagram); a UDP address becomes a telemetry peer only after it has sent one
well-formed MAVLink message, and the peer table has a cap. Malformed frames come back as BAD_DATA
messages for the vehicle to count.
"""

from __future__ import annotations

import socket
import time

# the MAVLink 2 dialect module itself, so the vehicle speaks v2 however mavutil was configured
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge import signing
from sim_bridge.telemetry import StreamTable

PEER_TIMEOUT_WALL_S = 30.0
MAX_UDP_PEERS = 32
MAX_DATAGRAMS_PER_READ = 64
MAX_TCP_CHUNKS_PER_READ = 2
TCP_CHUNK_BYTES = 8192
MAX_SEEN_COMPONENTS = 64


class RxCounters:
    """What the links counted below the message level (the vehicle counts the rest)."""

    def __init__(self):
        self.datagrams = 0
        self.bytes = 0
        self.truncated = 0
        self.peers_refused = 0


def _parser():
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return p


def _reset(parser) -> int:
    """Forget a parser's partial frame; returns how many bytes it was holding."""
    left = parser.buf_len()
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
    return left


def _parse(parser, data: bytes) -> list:
    """Every frame in `data` (BAD_DATA for garbage); a parser exception becomes one BAD_DATA."""
    try:
        return parser.parse_buffer(data) or []
    except Exception as exc:  # pymavlink raises more than MAVError on some malformed payloads
        _reset(parser)
        return [mavlink.MAVLink_bad_data(bytearray(data[:32]), f"parser error: {exc}")]


def is_valid(msg) -> bool:
    """A well-formed message of a known type (not BAD_DATA, not an unknown id)."""
    kind = msg.get_type()
    return kind != "BAD_DATA" and not kind.startswith("UNKNOWN")


class Link:
    """One MAVLink channel: encoder (sysid/compid of the autopilot), streams, and where bytes go."""

    def __init__(self, name: str, profile: str, sysid: int, compid: int = 1, signing_key: bytes | None = None,
                 link_id: int = 0, counters: RxCounters | None = None):
        self.name = name
        self.mav = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.signed = signing_key is not None
        if self.signed:
            signing.sign_outgoing(self.mav, signing_key, link_id)
        self.streams = StreamTable(profile)
        self.counters = counters or RxCounters()
        self.sent = 0
        self.forwarded = 0
        self.received = 0
        self.closed = False
        self.origin_announced = False  # GPS_GLOBAL_ORIGIN goes out once per link unasked, as PX4's stream
        self.seen: dict[tuple[int, int], None] = {}  # (sysid, compid) heard here, least recent first

    def send(self, msg) -> None:
        if msg is not None and not self.closed:
            if self.signed:  # keep the signing clock at wall time, or fresh listeners take us for a replay
                self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing.timestamp_now())
            self.mav.send(msg)
            self.sent += 1

    def forward(self, raw: bytes) -> None:
        """Pass on another party's frame unchanged (its own ids, sequence and signature)."""
        if not self.closed:
            self.write(raw)
            self.forwarded += 1

    def saw(self, sysid: int, compid: int) -> None:
        """Remember a sender; the table keeps the MAX_SEEN_COMPONENTS most recent (strangers cannot fill it)."""
        key = (sysid, compid)
        self.seen.pop(key, None)
        self.seen[key] = None
        if len(self.seen) > MAX_SEEN_COMPONENTS:
            self.seen.pop(next(iter(self.seen)))

    def has_seen(self, sysid: int, compid: int) -> bool:
        """PX4's forwarding rule: a targeted message goes only to links where its target was heard."""
        return any(s == sysid and (compid == 0 or c == compid) for s, c in self.seen)

    def write(self, buf: bytes) -> None:  # the encoder's file
        raise NotImplementedError


class MemoryLink(Link):
    """A link without a socket (in-process tests, fuzzing, soaks): frames sent are kept, up to `keep`."""

    def __init__(self, name: str = "mem", profile: str = "onboard", sysid: int = 1, keep: int = 1000, **kw):
        super().__init__(name, profile, sysid, **kw)
        self.parser = _parser()
        self.keep = keep
        self.out: list[bytes] = []

    def write(self, buf: bytes) -> None:
        if len(self.out) >= self.keep:
            del self.out[: self.keep // 2]
        self.out.append(bytes(buf))

    def parse_datagram(self, data: bytes) -> list:
        """Frames in `data`, parsed as one UDP datagram (a trailing partial frame is counted as truncated)."""
        msgs = _parse(self.parser, data)
        if _reset(self.parser):
            self.counters.truncated += 1
        self.counters.datagrams += 1
        self.counters.bytes += len(data)
        self.received += len(msgs)
        return msgs

    def sent_messages(self) -> list:
        """Decode what was sent (BAD_DATA never expected)."""
        p = _parser()
        out = []
        for buf in self.out:
            out.extend(p.parse_buffer(buf) or [])
        return out


def _bind_udp(bind: tuple[str, int], avoid_ports: frozenset[int]) -> socket.socket:
    """A non-blocking UDP socket bound to `bind`; an OS-chosen port never lands on one of `avoid_ports`.

    The vehicle's own sockets take OS-chosen ports before its ground stations bind theirs, so without this
    the kernel may hand the vehicle the very port it is about to send to (a client then fails with
    "address already in use"). The losing sockets stay open until a good one is bound so the OS moves on.
    """
    held: list[socket.socket] = []
    try:
        for _ in range(16):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            sock.bind(bind)
            if bind[1] != 0 or sock.getsockname()[1] not in avoid_ports:
                sock.setblocking(False)
                return sock
            held.append(sock)
        raise OSError(f"no free UDP port on {bind[0]} outside {sorted(avoid_ports)}")
    finally:
        for h in held:
            h.close()


class UdpLink(Link):
    """A UDP socket that sends to a default target and to every peer that has sent to it."""

    def __init__(self, name: str, profile: str, sysid: int, bind: tuple[str, int], target: tuple[str, int] | None,
                 avoid_ports: frozenset[int] = frozenset(), **kw):
        super().__init__(name, profile, sysid, **kw)
        self.sock = _bind_udp(bind, avoid_ports)
        self.target = target
        self.parser = _parser()
        self.peers: dict[tuple[str, int], float] = {}  # addr -> last_seen_wall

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
        for addr, seen in list(self.peers.items()):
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

    def read(self) -> tuple[list, bool]:
        """Up to MAX_DATAGRAMS_PER_READ datagrams: (frames in arrival order, BAD_DATA included; more waiting)."""
        out = []
        c = self.counters
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out, False
            except OSError:
                return out, False
            c.datagrams += 1
            c.bytes += len(data)
            msgs = _parse(self.parser, data)
            if _reset(self.parser):
                c.truncated += 1
            addr = addr[:2]
            if addr in self.peers:
                self.peers[addr] = time.monotonic()
            elif any(is_valid(m) for m in msgs):
                if len(self.peers) < MAX_UDP_PEERS:
                    self.peers[addr] = time.monotonic()
                else:
                    c.peers_refused += 1
            out.extend(msgs)
            self.received += len(msgs)
        return out, True

    def close(self) -> None:
        self.closed = True
        self.sock.close()


class TcpClientLink(Link):
    """One accepted TCP client; slow readers lose messages rather than stall the vehicle."""

    def __init__(self, name: str, sysid: int, sock: socket.socket, addr, **kw):
        super().__init__(name, "gcs", sysid, **kw)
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

    def read(self) -> tuple[list, bool]:
        """Up to MAX_TCP_CHUNKS_PER_READ chunks: (frames, BAD_DATA included; more waiting)."""
        out = []
        c = self.counters
        for _ in range(MAX_TCP_CHUNKS_PER_READ):
            try:
                data = self.sock.recv(TCP_CHUNK_BYTES)
            except (BlockingIOError, InterruptedError):
                return out, False
            except OSError:
                self.closed = True
                return out, False
            if not data:
                self.closed = True
                return out, False
            c.bytes += len(data)
            msgs = _parse(self.parser, data)
            out.extend(msgs)
            self.received += len(msgs)
        return out, True

    def close(self) -> None:
        self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass


class TcpServer:
    """Accepts MAVLink TCP clients (as PX4 SITL's TCP port)."""

    def __init__(self, bind: tuple[str, int], sysid: int, max_clients: int = 16, **link_kw):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(bind)
        self.sock.listen(8)
        self.sock.setblocking(False)
        self.sysid = sysid
        self.max_clients = max_clients
        self.link_kw = link_kw
        self.refused = 0
        self._n = 0

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def describe(self) -> str:
        host, port = self.local_address
        return f"mavlink-tcp tcp {host}:{port} (server, one link per client)"

    def fileno(self) -> int:
        return self.sock.fileno()

    def accept(self, n_clients: int) -> TcpClientLink | None:
        """The next client, or None (none waiting, or `n_clients` already at the cap: that one is closed)."""
        try:
            conn, addr = self.sock.accept()
        except (BlockingIOError, InterruptedError, OSError):
            return None
        if n_clients >= self.max_clients:
            self.refused += 1
            conn.close()
            return None
        self._n += 1
        kw = dict(self.link_kw)
        kw["link_id"] = (kw.get("link_id", 2) + self._n) & 0xFF
        return TcpClientLink(f"tcp{self._n}", self.sysid, conn, addr, **kw)

    def close(self) -> None:
        self.sock.close()
