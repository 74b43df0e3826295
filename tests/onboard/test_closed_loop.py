"""Closed-loop missions against a real sim_bridge process (agent, vehicle, ground station all separate)."""

import shutil
from pathlib import Path

import pytest
from pymavlink import mavutil

from hett_uav import px4
from hett_uav.onboard.logs import read_jsonl
from hett_uav.onboard.missions import load_mission, run_mission

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]
HERE = Path(__file__).parent / "missions"


def fly(name, root, tmp_path):
    r = run_mission(load_mission(HERE / f"{name}.yaml"), root, tmp_path)
    assert r.passed, r.reasons
    return r


def test_successful_flight(tiny_root, tmp_path):
    r = fly("reach_merton_hall", tiny_root, tmp_path)
    assert r.outcome == "arrived" and r.ne_m < 10
    logs = Path(r.log_dir) / "logs"
    for name in ("flight.tlog", "decisions.jsonl", "summary.json", "flight.png"):
        assert (logs / name).stat().st_size > 0
    log = mavutil.mavlink_connection(str(logs / "flight.tlog"))
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    log.close()
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "SET_POSITION_TARGET_LOCAL_NED", "STATUSTEXT"} <= kinds
    decisions = [r for r in read_jsonl(logs / "decisions.jsonl") if r["kind"] == "decision"]
    assert decisions[-1]["stop"] and decisions[0]["stage"] == "coarse"


def _tlog(path):
    """Every message of a .tlog, in order."""
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (m := log.recv_match()) is not None:
        out.append(m)
    log.close()
    return out


def test_global_int_setpoints_and_landing(tiny_root, tmp_path):
    r = fly("global_int_land", tiny_root, tmp_path)
    assert r.outcome == "arrived"
    msgs = _tlog(Path(r.log_dir) / "logs" / "flight.tlog")
    sent = [m for m in msgs if m.get_type().startswith("SET_POSITION_TARGET")]
    # the agent flew on GLOBAL_INT setpoints only (frame 5, position + yaw), none in LOCAL_NED
    assert len(sent) > 20 and {m.get_type() for m in sent} == {"SET_POSITION_TARGET_GLOBAL_INT"}
    assert {m.coordinate_frame for m in sent} == {mavutil.mavlink.MAV_FRAME_GLOBAL_INT}
    assert all(abs(m.lat_int) > 0 and abs(m.lon_int) > 0 for m in sent)
    # ... and the vehicle followed them: its position target echoed them back in the global frame
    echoed = [m for m in msgs if m.get_type() == "POSITION_TARGET_GLOBAL_INT" and m.get_srcComponent() == 1]
    assert echoed and any(abs(e.lat_int - sent[-1].lat_int) < 50 for e in echoed)
    # landing: the vehicle reported Land, then on the ground and disarmed
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert any(m.custom_mode == px4.LAND.custom_mode for m in hb)
    landed = [m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert landed and landed[-1].landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
    assert not hb[-1].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_refused_instruction_never_arms(tiny_root, tmp_path):
    r = fly("refuse_unknown_landmark", tiny_root, tmp_path)
    assert r.exit_code == 2
    assert "nearest known landmarks" in (Path(r.log_dir) / "agent.out").read_text()


def test_operator_takeover(tiny_root, tmp_path):
    r = fly("operator_takeover", tiny_root, tmp_path)
    assert r.outcome == "operator_takeover"


@pytest.mark.skipif(shutil.which("mavproxy.py") is None and not Path("/work/venv/bin/mavproxy.py").exists(),
                    reason="MAVProxy not installed")
def test_watched_by_mavproxy(tiny_root, tmp_path):
    fly("watched_by_mavproxy", tiny_root, tmp_path)
