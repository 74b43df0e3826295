"""Agent-side MAVLink 2 signing (issue 6, item 1): the agent signs every packet with a key from a file or
$HETT_UAV_SIGNING_KEY, never from the command line; a peer that requires signing accepts all of them; an
unsigned or wrongly keyed agent gets nothing through; the agent drops (and counts) unsigned telemetry."""

from __future__ import annotations

import hashlib
import os
import secrets
import subprocess
import sys
import time
from argparse import Namespace

import pytest
from harness import NEAR_INSTRUCTION, mavlink, mavutil, wait_until

from hett_uav.onboard import cli_fly
from hett_uav.onboard.link import MavlinkVehicle, parse_signing_key
from hett_uav.onboard.simproc import free_udp_port


def _signing_timestamp() -> int:
    """MAVLink signing time: 10 us units since 2015-01-01 (as mavutil.setup_signing)."""
    return int((time.time() - 1420070400) * 100 * 1000)


class SignatureGate:
    """Accepts a datagram only if every packet in it is signed with `key` (unsigned ones are refused)."""

    def __init__(self, key: bytes):
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.mav.signing.secret_key = key
        self.mav.signing.allow_unsigned_callback = lambda mav, msg_id: False
        self.accepted = self.rejected = 0

    def __call__(self, data: bytes) -> bool:
        msgs = self.mav.parse_buffer(data) or []
        ok = bool(msgs) and all(m.get_type() != "BAD_DATA" for m in msgs)
        if ok:
            self.accepted += len(msgs)
        else:
            self.rejected += 1
        return ok


class Resigner:
    """Re-signs the (unsigned) simulator's packets with `key`, as a signing vehicle would send them."""

    def __init__(self, key: bytes):
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.enc = mavlink.MAVLink(self, srcSystem=1, srcComponent=1)
        self.enc.signing.secret_key = key
        self.enc.signing.sign_outgoing = True
        self.enc.signing.link_id = 7
        self.enc.signing.timestamp = _signing_timestamp()
        self._out = bytearray()

    def write(self, buf: bytes) -> None:
        self._out += buf

    def __call__(self, data: bytes) -> bytes:
        self._out = bytearray()
        for m in self.parser.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            self.enc.srcSystem, self.enc.srcComponent = m.get_srcSystem(), m.get_srcComponent()
            self.enc.seq = m.get_seq()
            self.enc.send(m)
        return bytes(self._out)


@pytest.mark.mavlink
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_signed_flight_with_key_from_environment(rig):
    passphrase = "correct horse battery staple " + secrets.token_hex(4)
    key = hashlib.sha256(passphrase.encode()).digest()
    r = rig(relay=True)
    gate = SignatureGate(key)
    r.udp_relay.check_up = gate
    r.udp_relay.rewrite_down = Resigner(key)
    agent = r.start_agent(NEAR_INSTRUCTION, env={cli_fly.SIGNING_ENV: passphrase})
    rc = agent.wait(60.0)
    assert rc == 0 and agent.summary()["outcome"] == "arrived", agent.output
    # everything the agent sent passed a gate that drops unsigned and wrongly signed packets
    assert gate.accepted > 200 and gate.rejected == 0
    # the key appears nowhere: not on its command line, not in what it printed or logged
    logs = agent.log_dir
    texts = [agent.output, " ".join(agent.cmd), (logs / "decisions.jsonl").read_text(),
             (logs / "summary.json").read_text()]
    for secret in (passphrase, key.hex()):
        assert not any(secret in t for t in texts)


def _peer_listen(peer, seconds: float) -> tuple[int, int]:
    """(signed packets from the agent the peer accepted, packets it dropped) over `seconds`."""
    ok = bad = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        peer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_STANDBY)
        while (m := peer.recv_match(blocking=True, timeout=0.02)) is not None:
            if m.get_type() == "BAD_DATA":
                bad += 1
            elif m.get_srcComponent() == 191:
                ok += 1
    return ok, bad


@pytest.mark.mavlink
def test_key_file_signs_and_wrong_or_no_key_gets_nothing_through(tmp_path):
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(secrets.token_hex(32) + "\n")
    key = cli_fly.signing_key(Namespace(signing_key_file=str(key_file)))
    assert key == bytes.fromhex(key_file.read_text().strip())
    port = free_udp_port()
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    peer.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda mav, msg_id: False)
    results = {}
    try:
        for label, agent_key in (("same key", key), ("no key", None), ("other key", secrets.token_bytes(32))):
            v = MavlinkVehicle(f"udpin:127.0.0.1:{port}", speedup=10.0, signing_key=agent_key, heartbeat_hz=2.0)
            try:
                ok, bad = _peer_listen(peer, 0.6)
                v.statustext("signed?")
                more_ok, more_bad = _peer_listen(peer, 0.2)
                results[label] = (ok + more_ok, bad + more_bad, v.telemetry().heartbeat_age_s,
                                  v.signature_rejects, v.peer_lock.peer)
            finally:
                v.close()
    finally:
        peer.close()
    ok, bad, hb_age, _, _ = results["same key"]
    assert ok >= 5 and bad == 0 and hb_age < 3.0
    # without a key the agent takes the peer for the vehicle, but the peer drops all it sends
    assert results["no key"][0] == 0 and results["no key"][1] >= 5, results["no key"]
    # with another key the peer never proves itself: the agent drops its packets, counts them, and
    # sends it nothing at all (it is not locked to any peer)
    ok, bad, hb_age, rejects, peer = results["other key"]
    assert ok == 0 and bad == 0 and peer is None and hb_age == float("inf") and rejects >= 3


@pytest.mark.mavlink
def test_agent_with_a_key_drops_unsigned_telemetry_and_says_why():
    port = free_udp_port()
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    v = MavlinkVehicle(f"udpin:127.0.0.1:{port}", speedup=10.0, signing_key=secrets.token_bytes(32))
    try:
        def sent_and_counted():
            peer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3)
            peer.mav.global_position_int_send(1000, 524775000, -19020000, 10000, 0, 0, 0, 0, 0)
            return v.signature_rejects >= 6
        wait_until(sent_and_counted, 5.0, "the agent to count unsigned packets", poll_s=0.02)
        t = v.telemetry()
        assert t.heartbeat_age_s == float("inf") and not t.has_position  # nothing unsigned was believed
        with pytest.raises(Exception, match="signed with another key"):
            v.wait_ready(timeout_s=0.3)
    finally:
        v.close()
        peer.close()


def test_passphrase_and_hex_keys():
    assert parse_signing_key("a" * 64) == bytes.fromhex("a" * 64)
    assert parse_signing_key("  pass phrase \n") == hashlib.sha256(b"pass phrase").digest()
    with pytest.raises(Exception, match="empty signing key"):
        parse_signing_key("  \n")


def _fly(*args, env=None):
    return subprocess.run([sys.executable, "-m", "hett_uav.cli", "fly", *args], capture_output=True, text=True,
                          timeout=60, env=dict(os.environ, **(env or {})))


def test_no_key_on_the_command_line(tiny_root, tmp_path):
    help_text = _fly("--help").stdout
    assert "--signing-key-file" in help_text and "--signing-key " not in help_text
    secret = "hunter2-" + secrets.token_hex(4)
    p = _fly("--signing-key", secret, "--instruction", "x")
    assert p.returncode == 2 and "never put a signing key on the command line" in p.stderr
    assert secret not in p.stderr + p.stdout
    p = _fly("--data", str(tiny_root), "--instruction", "merton hall", "--policy", "scripted",
             "--signing-key-file", str(tmp_path / "missing.key"), "--log-dir", str(tmp_path / "logs"))
    assert p.returncode == 2
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "missing.key" in err[0] and "--signing-key-file" in err[0]
    empty = tmp_path / "empty.key"
    empty.write_text("\n")
    p = _fly("--data", str(tiny_root), "--instruction", "merton hall", "--policy", "scripted",
             "--signing-key-file", str(empty), "--log-dir", str(tmp_path / "logs2"))
    assert p.returncode == 2 and "empty signing key" in p.stderr
