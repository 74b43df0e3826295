"""Hostile and broken input: property-based fuzzing of the parse and command paths (in-process, with
hypothesis), then floods and garbage over loopback to every port, MAVLink UDP/TCP and the camera."""

from __future__ import annotations

import math
import random
import socket
import struct
import subprocess
import sys
import time

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from sim_helpers import Gcs, free_port, thread_cpu_s

from sim_bridge import camera as C, redteam as R
from sim_bridge.commander import Mode
from sim_bridge.link import MemoryLink
from sim_bridge.params import PARAM_DEFS
from sim_bridge.vehicle import SimVehicle, VehicleConfig
from sim_bridge.world import World

pytestmark = pytest.mark.mavlink

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
KEY = b"\x42" * 32
FLAT = World.flat("birmingham_block_99", -100.0, -100.0, 100.0, 100.0, 12.0)
GCS = R.encoder(sysid=255, compid=190)

f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
i32 = st.integers(-(1 << 31), (1 << 31) - 1)
i16 = st.integers(-(1 << 15), (1 << 15) - 1)


def _vehicle(require_signing: bool = False) -> tuple[SimVehicle, MemoryLink]:
    v = SimVehicle(VehicleConfig(world=FLAT, speedup=None, api_port=None, gcs_port=None,
                                 signing_key=KEY if require_signing else None, require_signing=require_signing))
    link = v.add_link(MemoryLink(keep=200))
    v.run_steps(60)
    return v, link


def _assert_sane(v: SimVehicle) -> None:
    assert v.internal_errors == 0, v.rx.last_problem
    s = v.commander.state
    values = (s.x_m, s.y_m, s.z_m, s.ve_m_s, s.vn_m_s, s.vu_m_s, s.yaw_rad, s.yaw_rate_rad_s)
    assert all(math.isfinite(x) for x in values), values
    assert s.z_m >= FLAT.ground_level_m - 1e-6
    assert math.hypot(s.ve_m_s, s.vn_m_s) <= v.params["MPC_XY_VEL_MAX"] + 0.5
    for p in PARAM_DEFS:
        assert p.min_value <= v.params[p.name] <= p.max_value, p.name


# ---------------------------------------------------------------------------------------------- bytes
def _valid_frames() -> list[bytes]:
    rng = random.Random(5)
    return [R.arm_command(GCS), R.takeoff_command(GCS), R.setpoint_local(GCS, 1, 2, -3), R.heartbeat(GCS)] + [
        R.out_of_range(GCS, rng) for _ in range(12)]


VALID = _valid_frames()
mutated = st.tuples(st.sampled_from(VALID), st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), max_size=4),
                    st.integers(0, 400)).map(
    lambda t: bytes(b if i not in dict(t[1]) else dict(t[1])[i] for i, b in enumerate(t[0]))[: max(1, t[2])])
datagram = st.one_of(st.binary(max_size=600), mutated, st.lists(mutated, max_size=4).map(b"".join))


@FUZZ
@given(st.lists(datagram, min_size=1, max_size=6))
def test_random_and_mutated_bytes_are_dropped_and_counted(datagrams):
    """With signing required nothing forged can be accepted: every frame is dropped and counted."""
    v, link = _vehicle(require_signing=True)
    x0, y0 = v.commander.state.x_m, v.commander.state.y_m
    for d in datagrams:
        v.receive_datagram(d, link)
    v.run_steps(3)
    _assert_sane(v)
    assert v.rx.counts["accepted"] == 0
    assert not v.commander.armed and (v.commander.state.x_m, v.commander.state.y_m) == (x0, y0)
    if any(datagrams):
        assert v.rx.total >= 1


# ------------------------------------------------------------------------------ well-formed, nasty values
local_sp = st.builds(lambda fr, mask, fl: GCS.set_position_target_local_ned_encode(0, 1, 1, fr, mask, *fl),
                     st.sampled_from([1, 7, 8, 9, 0, 3]),
                     st.sampled_from([0, 0b100111111000, 0b110111000111, 0b100111000000, 0xFFFF]),
                     st.tuples(*[f32] * 11))
global_sp = st.builds(lambda fr, mask, la, lo, fl: GCS.set_position_target_global_int_encode(0, 1, 1, fr, mask, la,
                                                                                             lo, *fl),
                      st.sampled_from([0, 3, 5, 6, 1]), st.sampled_from([0, 0b100111111000, 0b110111000111]),
                      i32, i32, st.tuples(*[f32] * 9))
cmd_long = st.builds(lambda c, fl: GCS.command_long_encode(1, 1, c, 0, *fl),
                     st.sampled_from([400, 176, 22, 21, 20, 192, 178, 511, 512, 520, 410, 300, 224, 183]),
                     st.tuples(*[f32] * 7))
cmd_int = st.builds(lambda fr, c, fl, x, y, z: GCS.command_int_encode(1, 1, fr, c, 0, 0, *fl, x, y, z),
                    st.sampled_from([0, 3, 5, 6, 11]), st.sampled_from([192, 22, 176, 400]),
                    st.tuples(*[f32] * 4), i32, i32, f32)
#: The simulated environment (wind, GPS noise) is left out: it moves the truth, which the checks bound.
ENVIRONMENT = {"SIM_WIND_SPD", "SIM_WIND_DIR", "SIM_GPS_NOISE"}
param_set = st.builds(lambda n, val, t: GCS.param_set_encode(1, 1, n, val, t),
                      st.sampled_from([p.name.encode() for p in PARAM_DEFS if p.name not in ENVIRONMENT]
                                      + [b"NOPE", b"\xff"]), f32,
                      st.sampled_from([6, 9, 0, 255]))
manual = st.builds(lambda a, b, c, d: GCS.manual_control_encode(1, a, b, c, d, 0), i16, i16, i16, i16)
set_mode = st.builds(lambda b, c: GCS.set_mode_encode(1, b, c), st.integers(0, 255), st.integers(0, (1 << 32) - 1))
nasty_message = st.one_of(local_sp, global_sp, cmd_long, cmd_int, param_set, manual, set_mode)


@pytest.fixture(scope="module")
def flyer():
    """One vehicle flying Offboard, shared by the examples (state carries over: stateful fuzzing)."""
    v, link = _vehicle()
    return v, link


def _get_flying(v: SimVehicle, link: MemoryLink) -> None:
    cmd = v.commander
    for p in PARAM_DEFS:
        if v.params[p.name] != p.default and p.name != "MAV_SYS_ID" and not p.read_only:
            v.params.set(p.name, p.default)
    if not cmd.armed:
        cmd.arm(force=True)
    if cmd.landed or cmd.mode not in (Mode.OFFBOARD, Mode.HOLD):
        cmd.set_mode(Mode.TAKEOFF)
        for _ in range(300):
            v.step()
            if not cmd.landed and cmd.mode == Mode.HOLD:
                break
    for _ in range(60):
        v.receive_datagram(R.setpoint_local(GCS, 0.0, 0.0, -5.0), link)
        v.step()
    cmd.set_mode(Mode.OFFBOARD)


@FUZZ
@given(st.lists(nasty_message, min_size=1, max_size=8), st.integers(1, 20))
def test_nasty_values_never_make_nan_jumps_or_bad_params(flyer, messages, steps):
    v, link = flyer
    if not v.commander.armed or v.commander.landed or v.commander.mode != Mode.OFFBOARD:
        _get_flying(v, link)
    for m in messages:
        v.receive_datagram(R.pack(GCS, m), link)
        s = v.commander.state
        before = (s.x_m, s.y_m, s.z_m)
        for _ in range(steps):
            v.step()
            now = (s.x_m, s.y_m, s.z_m)
            # the point mass cannot jump: at most the speed limit times one step, plus the climb limit
            assert math.dist(before, now) <= (20.0 + 8.0) * v.clock.dt_s + 1e-6
            before = now
        _assert_sane(v)


@FUZZ
@given(st.tuples(st.sampled_from([16, 22, 21, 17, 19, 20, 178, 31000]), st.sampled_from([0, 3, 5, 6, 2, 10]),
                 st.tuples(*[f32] * 4), i32, i32, f32))
def test_mission_items_with_nasty_values_are_refused_or_flown_sanely(flyer, item):
    v, link = flyer
    command, frame, params, x, y, z = item
    if not v.commander.armed or v.commander.landed:
        _get_flying(v, link)
    v.commander.set_mode(Mode.HOLD)
    link.out.clear()
    v.receive_datagram(R.pack(GCS, GCS.mission_count_encode(1, 1, 1, 0)), link)
    v.receive_datagram(R.pack(GCS, GCS.mission_item_int_encode(1, 1, 0, frame, command, 0, 1, *params, x, y, z, 0)),
                       link)
    acks = [m for m in link.sent_messages() if m.get_type() == "MISSION_ACK"]
    assert acks, "every upload is answered"
    if acks[-1].type == 0:
        it = v.commander.mission.items[0]
        assert command in (20, 178) or math.isfinite(it.alt_m)
        v.commander.set_mode(Mode.MISSION)
    for _ in range(100):
        v.step()
    _assert_sane(v)


def test_nan_and_huge_setpoints_are_ignored_not_flown():
    """Offboard at a hover point; NaN/Inf/huge setpoints between good ones: no jump, counted, still Offboard."""
    v, link = _vehicle()
    link.keep = 100000
    _get_flying(v, link)
    for _ in range(400):
        v.receive_datagram(R.setpoint_local(GCS, 0.0, 0.0, -5.0), link)
        v.step()
    s = v.commander.state
    hover = (s.x_m, s.y_m, s.z_m)
    assert abs(v.commander.origin.xy_to_ned(*hover)[2] + 5.0) < 0.2
    before = v.rx.counts["invalid value"]
    bad = [(math.nan, 0, -5), (0, math.inf, -5), (0, 0, -math.inf), (1e38, 0, -5), (0, -3e37, -5), (0, 0, math.nan)]
    for i in range(100):
        v.receive_datagram(R.setpoint_local(GCS, *bad[i % len(bad)]), link)
        if i % 5 == 0:
            v.receive_datagram(R.setpoint_local(GCS, 0.0, 0.0, -5.0), link)
        v.step()
    assert v.commander.mode == Mode.OFFBOARD
    assert math.dist(hover, (s.x_m, s.y_m, s.z_m)) < 0.5
    assert v.rx.counts["invalid value"] - before == 100
    texts = [m.text for m in link.sent_messages() if m.get_type() == "STATUSTEXT"]
    assert any("invalid value" in t for t in texts) or v.rx.report(v.clock.now_s + 10.0) is not None


def test_drop_reports_are_rate_limited():
    v, link = _vehicle(require_signing=True)
    link.keep = 100000
    t0 = time.monotonic()
    for _ in range(2000):
        v.receive_datagram(R.arm_command(GCS), link)
        v.step()  # 40 s of sim time
    wall_s = time.monotonic() - t0
    texts = [m.text for m in link.sent_messages() if m.get_type() == "STATUSTEXT" and "Input dropped" in m.text]
    assert texts and "unsigned" in texts[0]
    assert len(texts) <= 40.0 / 5.0 + 1 and len(texts) <= wall_s / 1.0 + 1
    assert v.rx.counts["unsigned"] == 2000


# ---------------------------------------------------------------------------------------- over loopback
def _telemetry_window(g: Gcs, v: SimVehicle, kind: str, sim_s: float, frames: int = 0) -> tuple[float, float]:
    """Receive for `sim_s` of the vehicle's time and until it has taken in `frames` more frames: (`kind`
    messages per sim second, by their time_boot_ms; CPU seconds the vehicle's thread used per sim second).
    Sim time, CPU time and frame counts, not wall time: a loaded machine slows the vehicle and the flood
    down without changing any of them."""
    g.drain()  # what queued before the window is not part of the rate
    stamps_ms = []
    sim0, cpu0, rx0 = v.clock.now_s, thread_cpu_s(v._thread), v.rx.total
    deadline = time.monotonic() + 60.0
    while v.clock.now_s < sim0 + sim_s or v.rx.total < rx0 + frames:
        assert time.monotonic() < deadline, (f"in 60 s wall: {v.clock.now_s - sim0:.2f} s sim, "
                                             f"{v.rx.total - rx0} frames")
        m = g.recv(0.02)
        if m is not None and m.get_type() == kind:
            stamps_ms.append(m.time_boot_ms)
    cpu_per_sim_s = (thread_cpu_s(v._thread) - cpu0) / (v.clock.now_s - sim0)
    span_s = (stamps_ms[-1] - stamps_ms[0]) / 1000.0 if len(stamps_ms) > 1 else 0.0
    return ((len(stamps_ms) - 1) / span_s if span_s > 0 else 0.0), cpu_per_sim_s


@pytest.mark.slow
def test_udp_and_tcp_floods_keep_telemetry_going(world):
    """A flood of every kind of hostile frame from other processes, on the API port and a TCP link at once:
    telemetry keeps its rate (per sim second) and the vehicle's thread needs under one core to keep real
    time (its per-step input budget), so only a machine without a free core can slow it down."""
    port = free_port()
    g = Gcs(port)
    tcp_port = free_port(socket.SOCK_STREAM)
    v = SimVehicle(VehicleConfig(world=world, speedup=1.0, api_port=port, gcs_port=None, tcp_port=tcp_port))
    floods = []
    try:
        v.start()
        g.wait_heartbeat()
        base_hz, base_cpu = _telemetry_window(g, v, "GLOBAL_POSITION_INT", 1.0)
        for tcp in (False, True):
            target = v.endpoints["tcp" if tcp else "api"][1]
            cmd = [sys.executable, "-m", "sim_bridge.redteam", "flood", "--port", str(target), "--seconds", "120",
                   "--kinds", "random", "truncated", "bad_crc", "unknown_id", "out_of_range", "wrong_key"]
            floods.append(subprocess.Popen(cmd + (["--tcp"] if tcp else []), stdout=subprocess.DEVNULL))
        rx0 = v.rx.total
        wait_until = time.monotonic() + 60.0
        while v.rx.total < rx0 + 500:  # both floods started (a loaded machine starts Python slowly)
            assert time.monotonic() < wait_until, f"only {v.rx.total - rx0} flood frames in 60 s"
            g.recv(0.02)
        flood_hz, flood_cpu = _telemetry_window(g, v, "GLOBAL_POSITION_INT", 2.0, frames=5000)
        for p in floods:  # the TCP flood may have ended already: the vehicle stopped reading it (its budget)
            if p.poll() is None:
                p.kill()
                p.wait(5)
        assert flood_hz >= 0.5 * base_hz and flood_hz >= 20, (base_hz, flood_hz)
        assert flood_cpu < 1.0, f"the flood costs {flood_cpu:.2f} CPU s per sim s (idle {base_cpu:.2f})"
        assert v.error is None
        c = v.rx.counts
        assert c["corrupt"] > 0 and c["unknown id"] > 0 and c["invalid value"] > 0
        _assert_sane(v)
        g.wait_text("Input dropped", 5)
        # still answering commands after the flood, retransmitted as ground stations do: one CI run under load
        # got no ACK to a single try, likely a datagram lost while the socket still held the flood's backlog
        assert g.command(512, 148, timeout_s=3.0, tries=3) == 0
    finally:
        for p in floods:
            if p.poll() is None:
                p.kill()
                p.wait(5)
        v.stop()
        g.close()


def test_camera_survives_garbage_partial_requests_and_too_many_clients(make_vehicle):
    v, g = make_vehicle(camera=True)
    host, port = v.endpoints["camera"]
    header = struct.Struct(C.RESPONSE_FMT)

    def capture(sock) -> tuple:
        sock.sendall(struct.pack(C.REQUEST_FMT, C.REQUEST_MAGIC, C.VERSION, C.OP_CAPTURE))
        buf = b""
        while len(buf) < C.RESPONSE_SIZE:
            buf += sock.recv(C.RESPONSE_SIZE - len(buf))
        head = header.unpack(buf)
        left = head[-1]
        while left:
            left -= len(sock.recv(min(left, 1 << 20)))
        return head

    rng = random.Random(3)
    for _ in range(5):  # garbage: status 1 and closed
        with socket.create_connection((host, port), timeout=5) as s:
            s.sendall(b"XXXX" + R.random_bytes(rng, 60))
            reply = b""
            while len(reply) < C.RESPONSE_SIZE:
                chunk = s.recv(C.RESPONSE_SIZE - len(reply))
                assert chunk, "closed without an error reply"
                reply += chunk
            assert header.unpack(reply)[0] == C.RESPONSE_MAGIC and header.unpack(reply)[2] == C.STATUS_BAD_REQUEST
    idle = [socket.create_connection((host, port), timeout=5) for _ in range(C.MAX_CLIENTS + 4)]
    for s in idle[:4]:
        s.sendall(b"HC")  # a partial request, then silence
    try:
        with socket.create_connection((host, port), timeout=10) as s:
            head = capture(s)
            assert head[2] == C.STATUS_OK and head[0] == C.RESPONSE_MAGIC
    finally:
        for s in idle:
            s.close()
    st_ = v.camera.stats()
    assert st_["bad_requests"] == 5 and st_["clients_evicted"] >= 5
    assert len(v.camera._conns) <= C.MAX_CLIENTS
