import math
import time
from itertools import pairwise

import pytest

from hett_uav.errors import HettError
from hett_uav.onboard.link import GlobalSetpoint, LocalNedSetpoint
from hett_uav.onboard.setpoints import SetpointStreamer


def _sent_more(vehicle, n: int, timeout_wall_s: float = 10.0) -> None:
    """Wait until the vehicle has received more than `n` setpoints (the stream's first ones wait for its
    thread's map transforms)."""
    deadline = time.monotonic() + timeout_wall_s
    while len(vehicle.setpoints) <= n:
        assert time.monotonic() < deadline, f"no setpoint beyond {n} within {timeout_wall_s} s"
        time.sleep(0.002)


def _home(vehicle):
    t = vehicle.telemetry()
    return (t.home_lat_deg, t.home_lon_deg, t.home_alt_amsl_m)


def test_stream_keeps_going_while_the_policy_thinks(vehicle, limits, geo):
    """A CPU-bound main thread does not starve the stream. Gaps are measured in this process's CPU time:
    a machine that does not run the process at all (loaded) stops both clocks, a starved thread only one."""
    vehicle.speedup = 1.0
    cpu_stamps = []
    send = vehicle.send_setpoint

    def send_stamped(sp):
        cpu_stamps.append(time.process_time())
        send(sp)

    vehicle.send_setpoint = send_stamped
    s = SetpointStreamer(vehicle, limits, geo, _home(vehicle), rate_hz=20.0)
    s.set_target(150.0, 150.0, 60.0, 0.0)
    s.start()
    _sent_more(vehicle, 0)
    try:
        # a "policy" that holds the main thread for 0.6 s of CPU, longer than PX4's 0.5 s offboard-loss margin
        end = time.process_time() + 0.6
        while time.process_time() < end:
            sum(i * i for i in range(2000))
    finally:
        s.stop()
    gaps = [b - a for a, b in pairwise(cpu_stamps)]
    assert len(cpu_stamps) >= 8  # 20 Hz (wall) over >= 0.6 s (wall) is >= 12
    assert max(gaps) < 0.3  # never close to COM_OF_LOSS_T (1 s)
    n_after_stop = len(vehicle.setpoints)
    time.sleep(0.15)
    assert len(vehicle.setpoints) == n_after_stop  # stop() really stops


def test_resends_the_latest_target(vehicle, limits, geo):
    s = SetpointStreamer(vehicle, limits, geo, _home(vehicle), rate_hz=20.0)
    s.set_target(150.0, 150.0, 60.0, 0.0)
    s.start()
    _sent_more(vehicle, 0)
    s.set_target(200.0, 120.0, 60.0, 1.0)
    _sent_more(vehicle, len(vehicle.setpoints) + 1)  # one more may have read the old target already
    s.stop()
    last = vehicle.setpoints[-1][1]
    assert isinstance(last, LocalNedSetpoint)
    assert last.yaw_ned_rad == pytest.approx(math.pi / 2 - 1.0)
    # map (200, 120) from a home at map (100, 100): 100 m east, 20 m north, 50 m up
    assert (last.north_m, last.east_m, last.down_m) == pytest.approx((20.0, 100.0, -50.0), abs=0.05)


def test_global_and_local_frames_agree(vehicle, limits, geo):
    home = _home(vehicle)
    loc = SetpointStreamer(vehicle, limits, geo, home, frame="local_ned").make_setpoint(250.0, 80.0, 60.0, 0.3)[0]
    glo = SetpointStreamer(vehicle, limits, geo, home, frame="global_int").make_setpoint(250.0, 80.0, 60.0, 0.3)[0]
    assert isinstance(glo, GlobalSetpoint)
    n, e, d = vehicle.ned.wgs84_to_ned(glo.lat_deg, glo.lon_deg, glo.alt_amsl_m)
    assert (n, e, d) == pytest.approx((loc.north_m, loc.east_m, loc.down_m), abs=0.01)


def test_targets_outside_the_map_are_clamped(vehicle, limits, geo):
    s = SetpointStreamer(vehicle, limits, geo, _home(vehicle))
    t = s.set_target(5000.0, -300.0, 500.0, 0.0)
    assert t.clamped and (t.x_m, t.y_m, t.z_m) == (395.0, 5.0, limits.z_max)


def test_rate_below_10_hz_is_refused(vehicle, limits, geo):
    with pytest.raises(HettError, match="at least 10 Hz"):
        SetpointStreamer(vehicle, limits, geo, _home(vehicle), rate_hz=5.0)


def test_guard_can_hold_and_stop(vehicle, limits, geo):
    s = SetpointStreamer(vehicle, limits, geo, _home(vehicle), rate_hz=20.0)
    s.set_target(150.0, 150.0, 60.0, 0.0)
    hold = s.make_setpoint(100.0, 100.0, 60.0, 0.0)[0]
    state = {"action": hold}
    s.guard = lambda: state["action"]
    s.start()
    _sent_more(vehicle, 1)
    assert all(sp == hold for _, sp in vehicle.setpoints)
    state["action"] = "stop"
    s._thread.join(10.0)
    assert not s.running and s.stopped_by_guard
    s.stop()
