"""The one PX4 mode table (hett_uav/px4.py) against pymavlink's own PX4 decoding, and its users."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from hett_uav import px4  # noqa: E402


def test_table_matches_pymavlink_and_mavproxy_names():
    for mode in px4.MODES:
        assert mavutil.interpret_px4_mode(0, mode.custom_mode) == mode.mavproxy_name, mode
        assert mavutil.px4_map[mode.mavproxy_name][1:] == (mode.main, mode.sub), mode
        assert px4.by_custom_mode(mode.custom_mode) is mode
        for name in (mode.name, mode.px4_name, mode.mavproxy_name, mode.qgc_name.lower()):
            assert px4.by_name(name) is mode
        assert mode.do_set_mode_params() == (1.0, float(mode.main), float(mode.sub))
    assert px4.HOLD.custom_mode == (4 << 16) | (3 << 24) and px4.OFFBOARD.custom_mode == 6 << 16
    assert px4.mode_name(None) == "UNKNOWN" and px4.mode_name(123) == "custom 123"
    assert px4.by_custom_mode(px4.custom_mode_of(4, 9)) is None


def test_agent_vehicle_and_missions_use_the_table():
    from hett_uav.onboard import link
    from sim_bridge.modes import MODE_UNITS, Mode

    assert link.PX4_HOLD == px4.HOLD.custom_mode and link.PX4_OFFBOARD == px4.OFFBOARD.custom_mode
    assert link.mode_name is px4.mode_name
    for mode in Mode:
        assert px4.by_custom_mode(mode.custom_mode) is mode.value
        assert MODE_UNITS[mode].mode is mode
        assert MODE_UNITS[mode].auto == mode.value.auto
    assert set(MODE_UNITS) == set(Mode)
    assert Mode.from_main_sub(px4.MAIN_AUTO, 0) is Mode.HOLD  # PX4 loiters in AUTO without a sub mode
