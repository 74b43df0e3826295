"""Load: several vehicles (distinct system ids) and several ground stations at once; a short soak."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from sim_helpers import Gcs, free_port

from sim_bridge import redteam as R
from sim_bridge.link import _parser
from sim_bridge.soak import run_soak
from sim_bridge.vehicle import SimVehicle, VehicleConfig

pytestmark = pytest.mark.mavlink


class RawGcs:
    """A ground station on a plain UDP socket: it can talk to several vehicles and pick whom it addresses."""

    def __init__(self, sysid: int, port: int = 0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = R.encoder(sysid=sysid, compid=190)
        self.parser = _parser()
        self.seen: list = []

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, addr, msg) -> None:
        self.sock.sendto(R.pack(self.mav, msg), addr)

    def pump(self, wall_s: float) -> None:
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            self.seen.extend(m for m in (self.parser.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")

    def wait(self, pred, what: str, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self.seen:
                if pred(m):
                    return m
            self.pump(0.05)
        raise AssertionError(f"no {what} within {timeout_s} s")

    def close(self) -> None:
        self.sock.close()


class TcpGcs(RawGcs):
    def __init__(self, sysid: int, addr):
        self.sock = socket.create_connection(addr, timeout=5)
        self.sock.settimeout(0.05)
        self.mav = R.encoder(sysid=sysid, compid=190)
        self.parser = _parser()
        self.seen = []

    def send(self, addr, msg) -> None:
        self.sock.sendall(R.pack(self.mav, msg))


def _hb(m, sysid):
    return m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1


def _param(m, sysid, name):
    return m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sysid and m.param_id == name


def test_several_vehicles_and_ground_stations(world):
    """Three vehicles (sysids 1, 2, 3) report to one fleet GCS; vehicle 1 also serves two more UDP ground
    stations and two TCP ones. Each is addressed by system id; each GCS's request is answered."""
    fleet = RawGcs(250)
    vehicles, extra = [], []
    try:
        for sysid in (1, 2, 3):
            v = SimVehicle(VehicleConfig(world=world, speedup=5, api_port=None, gcs_port=fleet.port, sysid=sysid,
                                         tcp_port=free_port(socket.SOCK_STREAM) if sysid == 1 else None))
            vehicles.append(v.start())
        for sysid in (1, 2, 3):
            fleet.wait(lambda m, s=sysid: _hb(m, s), f"heartbeat of vehicle {sysid}")
        v1 = vehicles[0]
        # the fleet GCS changes one parameter on each vehicle, addressing it by system id
        for i, v in enumerate(vehicles):
            fleet.send(v.endpoints["gcs"], fleet.mav.param_set_encode(v.sysid, 1, b"MPC_XY_CRUISE", 6.0 + i, 9))
        for i, v in enumerate(vehicles):
            fleet.wait(lambda m, s=v.sysid: _param(m, s, "MPC_XY_CRUISE"), f"PARAM_VALUE from {v.sysid}")
            assert v.params["MPC_XY_CRUISE"] == 6.0 + i
        # a message for system 2 sent to vehicle 1 is not vehicle 1's business
        fleet.send(v1.endpoints["gcs"], fleet.mav.param_set_encode(2, 1, b"MPC_XY_CRUISE", 9.0, 9))
        fleet.pump(0.3)
        assert v1.params["MPC_XY_CRUISE"] == 6.0 and vehicles[1].params["MPC_XY_CRUISE"] == 7.0
        # four more ground stations on vehicle 1: two on its UDP GCS link, two over TCP
        extra = [RawGcs(240), RawGcs(241), TcpGcs(242, v1.endpoints["tcp"]), TcpGcs(243, v1.endpoints["tcp"])]
        for g in extra:
            g.send(v1.endpoints["gcs"], g.mav.heartbeat_encode(6, 8, 0, 0, 0))
            g.send(v1.endpoints["gcs"], g.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
        for g in extra:
            g.wait(lambda m: _hb(m, 1), f"heartbeat at GCS {g.mav.srcSystem}")
            g.wait(lambda m: _param(m, 1, "MIS_TAKEOFF_ALT"), f"PARAM_VALUE at GCS {g.mav.srcSystem}")
            assert not any(m.get_srcSystem() in (2, 3) for m in g.seen), "only vehicle 1 talks to its own GCSs"
        for k, g in enumerate(extra):
            g.send(v1.endpoints["gcs"], g.mav.param_set_encode(1, 1, b"NAV_ACC_RAD", 2.0 + k, 9))
            g.wait(lambda m, k=k: _param(m, 1, "NAV_ACC_RAD") and abs(m.param_value - (2.0 + k)) < 1e-6,
                   "its own param set echoed")
        assert v1.params["NAV_ACC_RAD"] == 5.0
        # PX4 forwarding: the TCP ground stations hear the UDP ones' heartbeats
        extra[2].wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 240, "a forwarded heartbeat")
        for v in vehicles:
            assert v.error is None and v.rx.counts["accepted"] > 0 and v.rx.dropped == 0
    finally:
        for v in vehicles:
            v.stop()
        for g in extra:
            g.close()
        fleet.close()


def test_cli_sysid_signing_and_stats(tmp_path):
    """`hett-uav sim --sysid 7 --signing-key-file F --require-signing`: signed heartbeats from 7, stats on USR1."""
    key_file = tmp_path / "key"
    key_file.write_text("fleet passphrase\n")
    port = free_port()
    g = Gcs(port)
    from sim_bridge.signing import parse_signing_key

    g.conn.setup_signing(parse_signing_key("fleet passphrase"), sign_outgoing=True)
    env = {k: v for k, v in os.environ.items() if k != "HETT_UAV_SIGNING_KEY"}
    proc = subprocess.Popen([sys.executable, "-m", "hett_uav.cli", "sim", "--no-camera", "--speedup", "5",
                             "--sysid", "7", "--api-port", str(port), "--gcs-port", "0", "--signing-key-file",
                             str(key_file), "--require-signing"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        lines = []
        while not lines or lines[-1] != "sim ready":
            line = proc.stdout.readline()
            assert line, f"sim exited: {proc.stderr.read()}"
            lines.append(line.strip())
        assert "sysid 7 signing required" in lines[0]
        hb = g.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, 20)
        assert hb.get_srcSystem() == 7
        g.conn.mav.param_request_read_send(7, 1, b"MAV_SYS_ID", -1)
        pv = g.wait("PARAM_VALUE", lambda m: m.param_id == "MAV_SYS_ID", 10)
        assert pv.get_srcSystem() == 7
        proc.send_signal(signal.SIGUSR1)
        stats_line = proc.stdout.readline().strip()
        assert stats_line.startswith("sim stats ")
        stats = json.loads(stats_line[len("sim stats "):])
        assert stats["accepted"] >= 1 and "unsigned" in stats
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        g.close()


@pytest.mark.slow
def test_soak_ten_minutes_of_sim_time_memory_is_flat():
    """10 min of sim time at 50 Hz position telemetry, signed, with missions, setpoints and garbage."""
    r = run_soak(600.0, sample_every_s=60.0, trace=False)
    assert r.position_msgs_per_sim_s == pytest.approx(50.0, abs=0.5)
    assert {"OFFBOARD", "MISSION"} <= r.modes_flown and r.mission_items_reached >= 3
    assert r.armed_at_end and r.rx["accepted"] > 10000 and r.rx["corrupt"] > 0
    _, rss_growth, block_growth = r.growth(after_sim_s=120.0)
    assert rss_growth < 4 * 1024 * 1024, r.samples
    assert block_growth < 2000, r.samples


def test_world_uses_the_data_roots_anchors(tmp_path, monkeypatch, raster):
    """Every vehicle of a fleet sits where the agent thinks: World.load reads `rgbd/anchors.json` as the agent."""
    from hett_uav.citynav import cache, decoded, raster as raster_mod
    from hett_uav.citynav.geo import default_anchor
    from sim_bridge.world import World

    (tmp_path / "rgbd").mkdir()
    (tmp_path / "rgbd" / "anchors.json").write_text(json.dumps(
        {raster.name: {"lat_deg": 47.5, "lon_deg": 8.25, "alt_amsl_m": 400.0}}))
    monkeypatch.setattr(cache, "ensure_data", lambda root: tmp_path)
    monkeypatch.setattr(cache, "default_map_name", lambda root: raster.name)
    monkeypatch.setattr(raster_mod, "load_map", lambda root, name: raster)
    monkeypatch.setattr(decoded, "load_map", lambda root, name: raster)  # World.load reads maps through decoded
    w = World.load(tmp_path, None)
    assert (w.geo.anchor.lat_deg, w.geo.anchor.lon_deg, w.geo.anchor.alt_amsl_m) == (47.5, 8.25, 400.0)
    (tmp_path / "rgbd" / "anchors.json").unlink()
    assert World.load(tmp_path, None).geo.anchor == default_anchor(raster.name)


def test_companion_messages_reach_the_ground_stations(world):
    """PX4 forwarding: the agent's (component 191) HEARTBEAT and STATUSTEXT on the API link reach a UDP and a
    TCP ground station; its commands to the autopilot are not forwarded; a reply addressed to a GCS goes
    only where that GCS was heard."""
    agent = RawGcs(1)
    agent.mav = R.encoder(sysid=1, compid=191)
    gcs = RawGcs(255)
    v = SimVehicle(VehicleConfig(world=world, speedup=5, api_port=agent.port, gcs_port=gcs.port,
                                 tcp_port=free_port(socket.SOCK_STREAM)))
    tcp = None
    try:
        v.start()
        tcp = TcpGcs(254, v.endpoints["tcp"])
        gcs.wait(lambda m: _hb(m, 1), "vehicle heartbeat on the GCS port")
        tcp.send(None, tcp.mav.heartbeat_encode(6, 8, 0, 0, 0))
        gcs.send(v.endpoints["gcs"], gcs.mav.heartbeat_encode(6, 8, 0, 0, 0))
        agent.send(v.endpoints["api"], agent.mav.heartbeat_encode(18, 8, 0, 0, 4))
        agent.send(v.endpoints["api"], agent.mav.statustext_encode(6, b"agent: heading to the church"))
        agent.send(v.endpoints["api"], agent.mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
        agent.send(v.endpoints["api"], agent.mav.command_ack_encode(31000, 0, 0, 0, 254, 190))
        for g in (gcs, tcp):
            g.wait(lambda m: m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191
                   and "church" in m.text, "the agent's STATUSTEXT")
            g.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191, "the agent's HEARTBEAT")
        gcs.pump(0.3)
        tcp.pump(0.3)
        assert not any(m.get_type() == "COMMAND_LONG" for m in gcs.seen + tcp.seen)
        assert any(m.get_type() == "COMMAND_ACK" and m.command == 31000 for m in tcp.seen)
        assert not any(m.get_type() == "COMMAND_ACK" and m.command == 31000 for m in gcs.seen)
        agent.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 255, "the GCS heartbeat, forwarded")
    finally:
        v.stop()
        if tcp is not None:
            tcp.close()
        gcs.close()
        agent.close()
