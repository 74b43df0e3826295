"""Faults in flight (issue 6, items 3 and 5): the agent killed, the link lost, frames late or missing, the
operator taking over, a geofence breach attempt, low battery. Vehicle (`hett-uav sim`), agent (`hett-uav fly
--connect`) and ground station are separate; the vehicle runs at 10x real time."""

from __future__ import annotations

import math

import pytest
import scenarios as S
from harness import GROUND_M, PX4_HOLD, SPEEDUP, X_MAX

from hett_uav.errors import EXIT_FLIGHT_FAILED, EXIT_OPERATOR
from sim_bridge.params import ParamStore

pytestmark = [pytest.mark.mavlink, pytest.mark.slow, pytest.mark.timeout(120)]


@pytest.mark.parametrize("obl_action", [5, 4, 3], ids=["hold", "land", "return"])
def test_agent_killed_vehicle_fails_safe_and_logs_survive(rig, obl_action):
    r = S.agent_killed(rig(params={"COM_OBL_RC_ACT": obl_action}), obl_action)
    # the vehicle leaves Offboard after COM_OF_LOSS_T of sim time and SIM_OF_LOSS_WALL of wall time
    # (whichever is longer at this speedup), plus one telemetry period
    assert r["mode"] == {5: "HOLD", 4: "LAND", 3: "RTL"}[obl_action]
    defaults = ParamStore()
    want_s = max(defaults["COM_OF_LOSS_T"], defaults["SIM_OF_LOSS_WALL"] * SPEEDUP)
    assert want_s - 0.5 <= r["reaction_sim_s"] <= want_s + 1.5, (r["reaction_sim_s"], want_s)
    # until then it flies on towards its last setpoint: at most full speed for the reaction, then braking
    v_max, a_max = defaults["MPC_XY_VEL_MAX"], defaults["MPC_ACC_HOR"]
    drift_m = v_max * (want_s + 0.5) + v_max ** 2 / (2 * a_max)
    assert "offboard signal lost" in r["failsafe_text"]
    # the failsafe leaves Offboard; once it ends by a disarm (after landing), PX4 and sim_bridge give
    # back the mode the user had chosen, so Offboard may come back last, with the vehicle on the ground
    assert r["modes_after"] and r["modes_after"][0] != "OFFBOARD" and "OFFBOARD" not in r["modes_after"][:-1]
    if obl_action == 5:  # holds where it was: stopped, near the kill point, at altitude
        after = r["samples_after"]
        assert r["max_from_kill_m"] < drift_m, (r["max_from_kill_m"], drift_m)
        assert math.hypot(after[-1].x_m - after[-6].x_m, after[-1].y_m - after[-6].y_m) < 1.0
        assert abs(after[-1].z_m - r["at_kill"].z_m) < 3.0
    elif obl_action == 4:  # lands below where it was
        assert r["max_from_kill_m"] < drift_m, (r["max_from_kill_m"], drift_m)
        assert r["samples_after"][-1].z_m < GROUND_M + 1.0
    else:  # returns home and never strays further than it already was
        kill_from_home_m = math.hypot(r["at_kill"].x_m - S.HOME.x_m, r["at_kill"].y_m - S.HOME.y_m)
        assert r["max_from_home_m"] <= kill_from_home_m + drift_m
    # logs survive kill -9: the .tlog reads to the end and reaches the last second (of vehicle time, the
    # .tlog's clock, onto which the kill is mapped by the ground station's clock estimate, which lags the
    # vehicle's on a loaded machine, so no upper bound); every JSONL line parses; its records are in UNIX time
    msgs, killed_s = r["tlog"], r["killed_log_s"]
    assert len(msgs) > 100 and not any(m.get_type() == "BAD_DATA" for m in msgs)
    assert msgs[-1]._timestamp >= killed_s - 1.0, msgs[-1]._timestamp - killed_s
    sent = [m for m in msgs if m.get_srcComponent() == 191 and m.get_type().startswith("SET_POSITION_TARGET")]
    assert sent and sent[-1]._timestamp >= killed_s - 1.0, sent[-1]._timestamp - killed_s
    records = r["records"]
    assert any(x["kind"] == "decision" for x in records)
    assert records[-1]["wall_time_s"] <= r["killed_unix_s"] + 0.01


def test_operator_takeover_stops_all_commanding(rig):
    r = S.operator_takeover(rig())
    assert r["rc"] == EXIT_OPERATOR and r["summary"]["outcome"] == "operator_takeover", r["output"]
    assert "operator took control (vehicle switched to HOLD)" in r["output"]
    # at most one setpoint can race the heartbeat that shows Hold; no command at all after it
    assert r["setpoints_after"] <= 1 and r["commands_after"] == 0
    assert r["modes_after"] == ["HOLD"]
    assert r["max_drift_m"] < 30.0


def test_late_frames_hold_and_never_decide_on_a_stale_frame(rig):
    r = S.camera_late(rig(camera_relay=True))
    assert r["rc"] == 0 and r["summary"]["outcome"] == "arrived", r["output"]
    assert r["stale_events"] >= 3
    assert r["requests"] >= len(r["decisions"]) + 3
    assert r["frame_ages_sim_s"] and max(r["frame_ages_sim_s"]) <= 1.5, r["frame_ages_sim_s"]


def test_missing_frames_end_the_flight_in_hold(rig):
    r = S.camera_missing(rig(camera_relay=True))
    assert r["rc"] == EXIT_FLIGHT_FAILED and r["summary"]["outcome"] == "camera_lost", r["output"]
    assert len(r["decisions"]) == 1  # never decided without a frame
    assert r["camera_holds"] == 10
    assert r["mode_at_end"] == PX4_HOLD


def test_link_lost_and_back_agent_holds_then_resumes(rig):
    r = S.link_lost_and_back(rig(relay=True, params={"COM_OF_LOSS_T": 10.0}))
    assert r["rc"] == 0 and r["summary"]["outcome"] == "arrived", r["output"]
    assert r["hold_before_resume"] and r["decisions_while_lost"] == 0
    assert r["dropped"][0] > 0 and r["dropped"][1] > 0
    assert r["modes_in_flight"] == ["OFFBOARD", "HOLD"], r["modes_in_flight"]  # no failsafe, Hold on arrival
    assert not r["failsafe_texts"]


def test_link_lost_for_good_agent_lands_as_configured(rig):
    r = S.link_lost_for_good(rig(relay=True), give_up_sim_s=3.0)
    assert r["rc"] == EXIT_FLIGHT_FAILED and r["summary"]["outcome"] == "telemetry_lost", r["output"]
    assert 3.0 <= r["reaction_sim_s"] <= 6.0, r["reaction_sim_s"]
    assert r["max_from_loss_m"] < 40.0 and r["final_z_m"] < GROUND_M + 1.0


def test_target_outside_the_map_is_clamped_by_the_agent(rig):
    r = S.fence_clamped_by_agent(rig(start=(1200.0, 2120.0, 0.0)))
    assert r["result"].outcome == "arrived"
    first = r["result"].decisions[0]
    assert first["clamped"] and first["target_xy_map"][0] == pytest.approx(r["limit_x_m"])
    assert r["max_x_m"] <= r["limit_x_m"] + 2.0
    assert not r["fence_texts"]


@pytest.mark.parametrize("gf_action", [2, 3], ids=["hold", "return"])
def test_raw_setpoint_beyond_the_fence_triggers_the_vehicle_geofence(rig, gf_action):
    r = S.fence_breach_raw(rig(start=(1200.0, 2120.0, 0.0), params={"GF_ACTION": gf_action}), gf_action)
    assert r["mode"] == {2: "HOLD", 3: "RTL"}[gf_action]
    assert "eofence" in r["text"] and -0.3 <= r["reaction_sim_s"] <= 0.5, r["reaction_sim_s"]
    assert r["max_x_m"] < r["fence_x_m"] + 30.0  # braking distance from 12 m/s, no fly-away
    if gf_action == 2:
        assert r["modes_after"] == ["HOLD"]
    else:
        assert r["final"].x_m < X_MAX


def test_low_battery_returns_home(rig):
    r = S.low_battery(rig(params={"SIM_BAT_START": 0.45}))
    assert "battery critical" in r["text"]
    assert r["reaction_sim_s"] <= 1.0
    assert r["rc"] == EXIT_FLIGHT_FAILED and "vehicle switched to RTL" in r["output"], r["output"]
    assert r["summary"]["outcome"] == "failsafe"
    assert r["max_from_home_m"] <= r["fault_from_home_m"] + 30.0

