import math
import time
from itertools import pairwise

import pytest

from hett_uav.errors import HettError
from hett_uav.onboard.link import GlobalSetpoint, LocalNedSetpoint
from hett_uav.onboard.setpoints import SetpointStreamer


def _home(vehicle):
    t = vehicle.telemetry()
    return (t.home_lat_deg, t.home_lon_deg, t.home_alt_amsl_m)


def test_stream_keeps_going_while_the_policy_thinks(vehicle, limits, geo):
    vehicle.speedup = 1.0
    s = SetpointStreamer(vehicle, limits, geo, _home(vehicle), rate_hz=20.0)
    s.set_target(150.0, 150.0, 60.0, 0.0)
    s.start()
    try:
        # a "policy" that holds the main thread for 0.6 s, longer than PX4's 0.5 s offboard-loss margin
        end = time.monotonic() + 0.6
        while time.monotonic() < end:
            sum(i * i for i in range(2000))
    finally:
        s.stop()
    times = [t for t, _ in vehicle.setpoints]
    gaps = [b - a for a, b in pairwise(times)]
    assert len(times) >= 8  # 20 Hz over 0.6 s is 12; the floor allows for a loaded CI machine
    assert max(gaps) < 0.3  # never close to COM_OF_LOSS_T (1 s)
    n_after_stop = len(vehicle.setpoints)
    time.sleep(0.15)
    assert len(vehicle.setpoints) == n_after_stop  # stop() really stops


def test_resends_the_latest_target(vehicle, limits, geo):
    s = SetpointStreamer(vehicle, limits, geo, _home(vehicle), rate_hz=20.0)
    s.set_target(150.0, 150.0, 60.0, 0.0)
    s.start()
    time.sleep(0.05)
    s.set_target(200.0, 120.0, 60.0, 1.0)
    time.sleep(0.05)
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
    time.sleep(0.05)
    assert vehicle.setpoints and all(sp == hold for _, sp in vehicle.setpoints)
    state["action"] = "stop"
    time.sleep(0.05)
    assert not s.running and s.stopped_by_guard
    s.stop()
