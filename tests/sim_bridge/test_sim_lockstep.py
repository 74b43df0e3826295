"""Lockstep: a client holds the vehicle's clock over the camera endpoint; everyone else sees it free-running."""

from __future__ import annotations

import socket
import struct
import time

import pytest

from hett_uav import wire
from hett_uav.onboard.camera import CameraClient
from hett_uav.onboard.lockstep import LockstepClient, LockstepError

pytestmark = pytest.mark.mavlink


def _wait_sim_time(v, at_least_s: float, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while v.clock.now_s < at_least_s:
        assert time.monotonic() < deadline, f"sim time stuck at {v.clock.now_s} (wanted {at_least_s})"
        time.sleep(0.005)


def test_run_until_holds_the_clock_and_the_frame_is_taken_there(make_vehicle):
    v, g = make_vehicle(speedup=None, camera=True, lockstep=True)
    ls = LockstepClient(*v.endpoints["camera"])
    try:
        t0 = ls.run_until(0.0)
        time.sleep(0.2)  # unpaced: free, the vehicle would run hundreds of steps in this time
        assert v.clock.now_s == t0
        t1 = ls.run_until(t0 + 1.0)
        assert t1 == pytest.approx(t0 + 1.0, abs=1e-6) and v.clock.now_s == t1
        while g.recv(0.2) is not None:  # drain the 1 s burst (more than a UDP buffer holds)
            pass
        t2 = ls.run_until(t1 + 0.03)
        assert t2 == pytest.approx(t1 + 0.02, abs=1e-6)  # the last step <= the request
        with CameraClient(*v.endpoints["camera"]) as cam:
            f1, f2 = cam.capture(5.0), cam.capture(5.0)
        assert f1.capture_time_s == f2.capture_time_s == v.clock.now_s
        # the vehicle marks every hold with a SYSTEM_TIME sent after that step's telemetry
        kinds = []
        while (m := g.recv(0.5)) is not None and m.get_type() != "SYSTEM_TIME":
            kinds.append(m.get_type())
        assert m is not None and m.time_boot_ms >= int(t2 * 1000) - 1
        assert "GLOBAL_POSITION_INT" in kinds  # that step's telemetry came first
    finally:
        ls.close()
    _wait_sim_time(v, v.clock.now_s + 5.0)  # the connection closed: the clock runs free again


def test_a_silent_lockstep_client_loses_its_hold_after_the_timeout(make_vehicle):
    v, g = make_vehicle(speedup=None, camera=True, lockstep=True, lockstep_timeout_wall_s=0.5)
    ls = LockstepClient(*v.endpoints["camera"])
    try:
        held = ls.run_until(0.5)
        time.sleep(0.2)
        assert v.clock.now_s == held
        _wait_sim_time(v, held + 5.0, timeout_s=5.0)  # silent for 0.5 s wall: free again
        assert v.clock.releases_by_timeout == 1
        g.wait_text("Lockstep client silent", 5.0)
        assert ls.run_until(v.clock.now_s + 1.0) > held  # asking again takes the hold back
    finally:
        ls.close()


def test_without_lockstep_the_vehicle_refuses_and_keeps_the_connection(make_vehicle):
    v, _g = make_vehicle(speedup=20.0, camera=True)
    ls = LockstepClient(*v.endpoints["camera"])
    try:
        with pytest.raises(LockstepError, match="lockstep is off"):
            ls.run_until(1.0)
        t = v.clock.now_s
        _wait_sim_time(v, t + 1.0)
        with pytest.raises(LockstepError, match="lockstep is off"):
            ls.run_until(1.0)  # the same connection still answers
    finally:
        ls.close()


def test_one_controller_at_a_time_and_bad_times_are_refused(make_vehicle):
    v, _g = make_vehicle(speedup=None, camera=True, lockstep=True)
    a, b = LockstepClient(*v.endpoints["camera"]), LockstepClient(*v.endpoints["camera"])
    try:
        held = a.run_until(0.2)
        with pytest.raises(LockstepError, match="another client"):
            b.run_until(10.0)
        assert v.clock.now_s == held
        raw = socket.create_connection(v.endpoints["camera"], timeout=5)
        raw.sendall(struct.pack(wire.CAMERA_REQUEST_FMT, wire.CAMERA_REQUEST_MAGIC, wire.CAMERA_VERSION,
                                wire.CAMERA_OP_RUN_UNTIL) + struct.pack("<d", float("nan")))
        head = raw.recv(wire.CAMERA_RESPONSE_SIZE)
        assert struct.unpack(wire.CAMERA_RESPONSE_FMT, head)[2] == wire.CAMERA_STATUS_BAD_REQUEST
        raw.close()
    finally:
        a.close()
        b.close()


def test_a_stock_client_sees_a_free_running_lockstep_vehicle(make_vehicle):
    """Nobody asks for lockstep: telemetry flows and sim time advances as without --lockstep."""
    v, g = make_vehicle(speedup=20.0, camera=True, lockstep=True)
    first = g.wait("GLOBAL_POSITION_INT", None, 5).time_boot_ms
    later = g.wait("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms > first + 2000, 5)
    assert later is not None and v.clock.holds == 0


def test_a_vehicle_held_at_boot_waits_for_its_client_then_runs_free_without_one(make_vehicle):
    v, _g = make_vehicle(speedup=None, camera=True, lockstep=True, lockstep_hold_at_boot=True,
                         lockstep_timeout_wall_s=3.0, gcs=False)
    time.sleep(0.2)
    assert v.clock.now_s == 0.0
    _wait_sim_time(v, 5.0, timeout_s=10.0)  # nobody asked within 3 s wall: it runs free


def test_a_longer_boot_hold_outlasts_the_lockstep_timeout_and_later_holds_get_the_lockstep_timeout(make_vehicle):
    """`--lockstep-boot-timeout`: the boot hold waits that long for its first client (fly loads its policy
    meanwhile), and once the client has taken the clock each hold lasts the lockstep timeout again."""
    v, _g = make_vehicle(speedup=None, camera=True, lockstep=True, lockstep_hold_at_boot=True,
                         lockstep_timeout_wall_s=1.0, lockstep_boot_timeout_wall_s=30.0, gcs=False)
    time.sleep(2.0)  # twice the lockstep timeout
    assert v.clock.now_s == 0.0 and v.clock.releases_by_timeout == 0
    ls = LockstepClient(*v.endpoints["camera"])
    try:
        assert ls.run_until(1.0) == pytest.approx(1.0, abs=1e-9)
        assert v.clock.hold_timeout_wall_s == 1.0
        _wait_sim_time(v, 5.0, timeout_s=10.0)  # the client went silent: after 1 s it runs free
        assert v.clock.releases_by_timeout == 1
    finally:
        ls.close()


def test_a_client_takes_a_vehicle_held_at_boot_from_t0(make_vehicle):
    v, _g = make_vehicle(speedup=None, camera=True, lockstep=True, lockstep_hold_at_boot=True, gcs=False)
    ls = LockstepClient(*v.endpoints["camera"])
    try:
        assert ls.run_until(0.0) == 0.0
        assert ls.run_until(2.0) == pytest.approx(2.0, abs=1e-9)
    finally:
        ls.close()
