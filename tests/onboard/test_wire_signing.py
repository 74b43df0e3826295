"""The shared MAVLink 2 signature verifier (hett_uav.wire_signing) and the agent's peer-locked udpin link."""

from __future__ import annotations

import os
import secrets
import socket
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from hett_uav.onboard.peer_udp import PeerLockedUdp  # noqa: E402
from hett_uav.wire_signing import SignatureVerifier, install_verifier, timestamp_now  # noqa: E402
from sim_bridge.signing import SignatureChecker  # noqa: E402

mavlink = mavutil.mavlink
FORGED = bytes.fromhex("fd09010000010100000000000000020c000003302600ffffffffffffef1d5964b1c8")


class _Sink:
    def __init__(self):
        self.out = bytearray()

    def write(self, buf):
        self.out += buf


def signed_heartbeat(key: bytes, link_id: int = 0, timestamp: int | None = None, sysid: int = 1) -> bytes:
    sink = _Sink()
    enc = mavlink.MAVLink(sink, srcSystem=sysid, srcComponent=1)
    enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.link_id = key, True, link_id
    enc.signing.timestamp = timestamp_now() if timestamp is None else timestamp
    enc.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3)
    return bytes(sink.out)


def test_forged_future_packet_changes_nothing_then_genuine_packets_pass():
    key = secrets.token_bytes(32)
    v = SignatureVerifier(key)
    assert v.verify(FORGED, 1, 1) == "bad signature" and v.streams == 0
    assert v.verify(signed_heartbeat(key), 1, 1) is None and v.streams == 1


def test_replays_and_old_new_streams_are_refused():
    key = secrets.token_bytes(32)
    v = SignatureVerifier(key)
    pkt = signed_heartbeat(key, link_id=3)
    assert v.verify(pkt, 1, 1) is None
    assert v.verify(pkt, 1, 1) == "replay"
    assert v.verify(signed_heartbeat(key, link_id=4), 1, 1) is None  # another link id: another stream
    two_minutes_ago = timestamp_now() - 120 * 100_000
    assert v.verify(signed_heartbeat(key, link_id=5, timestamp=two_minutes_ago), 1, 1) == "replay"
    assert v.rejects["replay"] == 2


def test_look_without_commit_records_nothing_and_the_table_is_bounded():
    key = secrets.token_bytes(32)
    v = SignatureVerifier(key, max_streams=4)
    pkt = signed_heartbeat(key)
    assert v.verify(pkt, 1, 1, commit=False) is None and v.streams == 0
    assert v.verify(pkt, 1, 1) is None  # the same packet still passes once for real
    for link_id in range(1, 10):
        assert v.verify(signed_heartbeat(key, link_id=link_id), 1, 1) is None
    assert v.streams == 4


def test_vehicle_uses_the_same_verifier():
    assert issubclass(SignatureChecker, SignatureVerifier)


def test_installed_verifier_keeps_a_pymavlink_parser_working_after_the_forged_packet():
    key = secrets.token_bytes(32)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    install_verifier(parser, SignatureVerifier(key))
    assert [m.get_type() for m in parser.parse_buffer(FORGED)] == ["BAD_DATA"]
    time.sleep(0.001)
    got = parser.parse_buffer(signed_heartbeat(key)) or []
    assert [m.get_type() for m in got] == ["HEARTBEAT"]


def _drain(sock) -> int:
    n = 0
    sock.setblocking(False)
    while True:
        try:
            sock.recv(65535)
        except BlockingIOError:
            return n
        n += 1


def test_peer_lock_talks_to_the_vehicle_only():
    link = PeerLockedUdp("127.0.0.1:0", target_system=1, source_system=1, source_component=191)
    port = link.port.getsockname()[1]
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    stranger, gcs, vehicle = socks
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        stranger.sendto(b"\x00", ("127.0.0.1", port))
        gcs.sendto(signed_heartbeat(secrets.token_bytes(32), sysid=2), ("127.0.0.1", port))  # another system
        time.sleep(0.05)
        assert link.recv() == b"" and link.peer is None
        link.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
        assert link.sent_before_lock == 1
        hb = signed_heartbeat(secrets.token_bytes(32))  # no key on the link: any vehicle heartbeat proves
        vehicle.sendto(hb, ("127.0.0.1", port))
        time.sleep(0.05)
        assert link.recv() == hb and link.peer == vehicle.getsockname()
        for _ in range(100):
            stranger.sendto(b"\x00", ("127.0.0.1", port))
        time.sleep(0.05)
        assert link.recv() == b"" and link.stranger_datagrams == 100
        link.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
        time.sleep(0.05)
        assert _drain(vehicle) == 1 and _drain(stranger) == 0 and _drain(gcs) == 0
        assert link.clients == {vehicle.getsockname()}
    finally:
        link.close()
        for s in socks:
            s.close()


def test_signed_peer_lock_needs_our_key():
    key = secrets.token_bytes(32)
    link = PeerLockedUdp("127.0.0.1:0", 1, SignatureVerifier(key), 1, 191)
    port = link.port.getsockname()[1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as impostor, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
        impostor.bind(("127.0.0.1", 0))
        vehicle.bind(("127.0.0.1", 0))
        impostor.sendto(signed_heartbeat(secrets.token_bytes(32)), ("127.0.0.1", port))
        impostor.sendto(FORGED, ("127.0.0.1", port))
        time.sleep(0.05)
        assert link.recv() == b"" and link.peer is None and link.signature_failures == 2
        vehicle.sendto(signed_heartbeat(key), ("127.0.0.1", port))
        time.sleep(0.05)
        assert link.recv() and link.peer == vehicle.getsockname()
    link.close()
