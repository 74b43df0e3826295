"""MAVLink 2 signing on the vehicle: the owner's signed link works, forged commands are dropped and counted."""

from __future__ import annotations

import hashlib
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sim_helpers import MAVPROXY, Gcs, Mavproxy, free_port, nan7, wait_for

from sim_bridge import redteam as R
from sim_bridge.commander import Mode
from sim_bridge.link import MemoryLink
from sim_bridge.signing import (
    SignatureChecker,
    SigningKeyError,
    load_signing_key,
    parse_signing_key,
)
from sim_bridge.vehicle import SimVehicle, VehicleConfig, VehicleError

pytestmark = pytest.mark.mavlink

PASSPHRASE = "correct-horse-battery"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()
WRONG_KEY = b"\x13" * 32


def test_key_format_matches_agent_and_mavproxy(tmp_path):
    from MAVProxy.modules.mavproxy_signing import SigningModule

    from hett_uav.onboard.link import parse_signing_key as agent_parse

    for text in ("ab" * 32, " " + "0F" * 32 + "\n", PASSPHRASE, PASSPHRASE + "\n", "g" * 64):
        assert parse_signing_key(text) == agent_parse(text), text
    assert parse_signing_key(PASSPHRASE) == SigningModule.passphrase_to_key(None, PASSPHRASE) == KEY
    assert parse_signing_key("ab" * 32) == bytes.fromhex("ab" * 32)
    key_file = tmp_path / "key"
    key_file.write_text(PASSPHRASE + "\n")
    assert load_signing_key(key_file, environ={}) == KEY
    assert load_signing_key(None, environ={"HETT_UAV_SIGNING_KEY": PASSPHRASE}) == KEY
    assert load_signing_key(None, environ={}) is None
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(SigningKeyError, match="empty"):
        load_signing_key(tmp_path / "empty", environ={})
    with pytest.raises(SigningKeyError, match="missing"):
        load_signing_key(tmp_path / "missing", environ={})


def _memory_vehicle(world, require: bool, key: bytes | None = KEY):
    v = SimVehicle(VehicleConfig(world=world, speedup=None, api_port=None, gcs_port=None, signing_key=key,
                                 require_signing=require))
    link = v.add_link(MemoryLink(keep=20000))
    v.run_steps(60)  # past the 1 s position-valid delay
    return v, link


def test_require_signing_drops_unsigned_wrong_tampered_and_replayed(world):
    v, link = _memory_vehicle(world, require=True)
    owner = R.encoder(sysid=255, compid=190, key=KEY, link_id=3)
    rng = random.Random(1)
    plain, wrong = R.encoder(), R.encoder(key=WRONG_KEY)
    sent = 0
    for kind in ("unsigned", "wrong_key", "tampered", "out_of_range"):
        for _ in range(25):
            v.receive_datagram(R.hostile_frame(kind, rng, plain, wrong), link)
            sent += 1
    v.run_steps(5)
    assert not v.commander.armed and v.commander.mode == Mode.HOLD
    c = v.rx.counts
    assert c["accepted"] == 0
    assert c["unsigned"] == 50 and c["bad signature"] == 50
    assert c["unsigned"] + c["bad signature"] == sent
    # a signed frame is accepted once; the same bytes again are a replay
    frame = R.pack(owner, owner.param_set_encode(1, 1, b"MPC_XY_CRUISE", 7.0, 9))
    v.receive_datagram(frame, link)
    assert v.params["MPC_XY_CRUISE"] == 7.0 and c["accepted"] == 1
    v.params.set("MPC_XY_CRUISE", 5.0)
    v.receive_datagram(frame, link)
    assert v.params["MPC_XY_CRUISE"] == 5.0 and c["replay"] == 1
    # the owner arms and takes off
    v.receive_datagram(R.arm_command(owner), link)
    v.receive_datagram(R.takeoff_command(owner), link)
    v.run_steps(300)
    assert v.commander.armed and v.commander.state.z_m > world.ground_level_m + 2.0
    acks = [m for m in link.sent_messages() if m.get_type() == "COMMAND_ACK" and m.command in (400, 22)]
    assert [a.result for a in acks] == [0, 0]


def test_forged_huge_timestamp_cannot_lock_the_owner_out(world):
    """pymavlink records a stream's timestamp before checking its signature; the vehicle must not."""
    v, link = _memory_vehicle(world, require=True)
    owner = R.encoder(sysid=255, compid=190, key=KEY, link_id=3)
    forger = R.encoder(sysid=255, compid=190, key=WRONG_KEY, link_id=3)
    forger.signing.timestamp = (1 << 48) - 10
    forger.signing.sign_outgoing = True
    v.receive_datagram(R.pack(forger, forger.param_set_encode(1, 1, b"MPC_XY_CRUISE", 9.0, 9)), link)
    v.receive_datagram(R.pack(owner, owner.param_set_encode(1, 1, b"MPC_XY_CRUISE", 6.0, 9)), link)
    assert v.rx.counts["bad signature"] == 1
    assert v.params["MPC_XY_CRUISE"] == 6.0


def test_signing_not_required_accepts_unsigned_but_never_a_bad_signature(world):
    v, link = _memory_vehicle(world, require=False)
    plain, wrong = R.encoder(sysid=255), R.encoder(sysid=254, key=WRONG_KEY)
    v.receive_datagram(R.pack(plain, plain.param_set_encode(1, 1, b"MPC_XY_CRUISE", 7.0, 9)), link)
    v.receive_datagram(R.pack(wrong, wrong.param_set_encode(1, 1, b"MPC_XY_CRUISE", 9.0, 9)), link)
    assert v.params["MPC_XY_CRUISE"] == 7.0
    assert v.rx.counts["bad signature"] == 1 and v.rx.counts["accepted"] == 1
    # what the vehicle sends is signed, and verifies with the shared key
    checker = SignatureChecker(KEY)
    sent = link.sent_messages()
    assert sent and all(checker.check(m) is None for m in sent[-50:])


def test_require_signing_needs_a_key(world):
    with pytest.raises(VehicleError, match="signing key"):
        SimVehicle(VehicleConfig(world=world, speedup=None, api_port=None, gcs_port=None, require_signing=True))
    env = {k: v for k, v in os.environ.items() if k != "HETT_UAV_SIGNING_KEY"}
    r = subprocess.run([sys.executable, "-m", "hett_uav.cli", "sim", "--require-signing", "--no-camera"],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode != 0 and "--signing-key-file" in r.stderr
    r = subprocess.run([sys.executable, "-m", "hett_uav.cli", "sim", "--signing-key", "hunter2", "--no-camera"],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 2 and "never put a signing key on the command line" in r.stderr
    assert "hunter2" not in r.stderr


def test_signed_owner_over_udp_while_strangers_are_dropped(world):
    """Over loopback: the owner's signed pymavlink GCS flies; a stranger's frames do nothing but get telemetry."""
    port = free_port()
    owner = Gcs(port)
    owner.conn.setup_signing(KEY, sign_outgoing=True)  # and rejects anything unsigned from the vehicle
    v = SimVehicle(VehicleConfig(world=world, speedup=10, api_port=port, gcs_port=None, signing_key=KEY,
                                 require_signing=True))
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    stranger.settimeout(0.2)
    try:
        v.start()
        owner.wait_heartbeat()
        owner.wait_armable()
        addr = v.endpoints["api"]
        rng = random.Random(2)
        plain, wrong = R.encoder(), R.encoder(key=WRONG_KEY)
        n_forged = 0
        for kind in ("unsigned", "wrong_key", "tampered"):
            for _ in range(30):
                stranger.sendto(R.hostile_frame(kind, rng, plain, wrong), addr)
                n_forged += 1
        heard = []
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(heard) < 3:
            try:
                heard.append(stranger.recv(4096))
            except TimeoutError:
                pass
        assert len(heard) >= 3, "telemetry must still reach an unsigned listener"
        v.wait_sim(1.0)
        c = v.rx.counts
        assert c["unsigned"] + c["bad signature"] == n_forged
        assert not v.commander.armed
        owner.wait_text("Input dropped", 15)
        owner.wait("SYS_STATUS", lambda m: m.errors_comm >= n_forged, 10)
        assert owner.command(400, 1) == 0
        assert owner.command(22, *nan7()) == 0
        owner.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 2, 30)
        assert v.rx.counts["accepted"] > 0
    finally:
        v.stop()
        owner.close()
        stranger.close()


@pytest.mark.slow
@pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy (mavproxy.py) not installed")
def test_mavproxy_gets_in_with_signing_key_passphrase(world, tmp_path):
    """The documented way in for a ground station: MAVProxy `signing key <passphrase>`."""
    port = free_port()
    v = SimVehicle(VehicleConfig(world=world, speedup=2.0, api_port=None, gcs_port=port, signing_key=KEY,
                                 require_signing=True))
    v.start()
    mp = Mavproxy(port, tmp_path)
    send = mp.send

    try:
        assert wait_for(lambda: v.rx.counts["unsigned"] > 0, 30), "MAVProxy never talked to the vehicle"
        send("param set MIS_TAKEOFF_ALT 7")
        # unsigned, MAVProxy cannot even fetch the parameter list, so nothing may change
        assert not wait_for(lambda: v.params["MIS_TAKEOFF_ALT"] == 7.0, 2.0), "an unsigned PARAM_SET was obeyed"
        send(f"signing key {PASSPHRASE}")
        # MAVProxy sends a PARAM_SET only for a parameter it has fetched, and its list download starts once the
        # vehicle answers it (signed now): ask again every 2 s, as an operator would, for up to 30 s
        let_in = False
        for _ in range(15):
            send("param set MIS_TAKEOFF_ALT 4")
            if wait_for(lambda: v.params["MIS_TAKEOFF_ALT"] == 4.0, 2.0):
                let_in = True
                break
        assert let_in, "the signed MAVProxy was not let in"
        assert v.rx.counts["accepted"] > 0
    finally:
        mp.stop()
        v.stop()
