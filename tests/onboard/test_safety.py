import math

import pytest
from hypothesis import given, settings, strategies as st

from hett_uav.onboard.link import FakeVehicle, Telemetry
from hett_uav.onboard.safety import RealVehicleError, SafetyError, SafetyLimits, check_simulator

LIM = SafetyLimits(0.0, 0.0, 400.0, 300.0, 30.0, 90.0, margin_m=5.0)


@settings(deadline=None)  # hypothesis's 200 ms per example is wall time: a loaded machine misses it
@given(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.floats(-1e4, 1e4))
def test_every_clamped_target_is_inside(x, y, z):
    cx, cy, cz, clamped = LIM.clamp(x, y, z)
    assert 5.0 <= cx <= 395.0 and 5.0 <= cy <= 295.0 and 30.0 <= cz <= 90.0
    assert clamped == ((cx, cy, cz) != (x, y, z))


def test_inside_target_is_unchanged():
    assert LIM.clamp(100.0, 100.0, 60.0) == (100.0, 100.0, 60.0, False)


@pytest.mark.parametrize("bad", [(math.nan, 1.0, 60.0), (1.0, math.inf, 60.0), (1.0, 1.0, -math.inf)])
def test_non_finite_targets_are_refused(bad):
    with pytest.raises(SafetyError, match="non-finite"):
        LIM.clamp(*bad)


def test_stale_and_missing_telemetry():
    fresh = Telemetry(lat_deg=52.0, lon_deg=-1.0, alt_amsl_m=50.0, position_age_s=0.2, heartbeat_age_s=0.5)
    assert LIM.telemetry_problem(fresh) is None
    old = Telemetry(lat_deg=52.0, lon_deg=-1.0, position_age_s=1.5, heartbeat_age_s=0.1)
    assert "old" in LIM.telemetry_problem(old)
    no_heartbeat = Telemetry(lat_deg=52.0, lon_deg=-1.0, position_age_s=0.1, heartbeat_age_s=4)
    assert "heartbeat" in LIM.telemetry_problem(no_heartbeat)
    assert "no position" in LIM.telemetry_problem(Telemetry())


def test_real_vehicle_refused_unless_allowed():
    real = FakeVehicle(is_simulator=False)
    with pytest.raises(RealVehicleError, match="--allow-real-vehicle"):
        check_simulator(real, allow_real_vehicle=False)
    assert "real vehicle" in check_simulator(real, allow_real_vehicle=True)
    assert check_simulator(FakeVehicle(), allow_real_vehicle=False).startswith("simulator")
