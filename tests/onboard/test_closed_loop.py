"""Closed-loop missions against a real sim_bridge process (agent, vehicle, ground station all separate)."""

import shutil
from pathlib import Path

import pytest
from pymavlink import mavutil

from hett_uav.onboard.logs import read_jsonl
from hett_uav.onboard.missions import load_mission, run_mission
from tinycity import make_tiny_city

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]
HERE = Path(__file__).parent / "missions"


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return make_tiny_city(tmp_path_factory.mktemp("tinycity"))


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


def test_global_int_setpoints_and_landing(tiny_root, tmp_path):
    r = fly("global_int_land", tiny_root, tmp_path)
    assert r.outcome == "arrived"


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
