"""The agent's own process under faults (issue 12, items 3-5): Ctrl-C / SIGTERM mid-flight, kill -9 of the
simulator `fly` started, a wrong --camera port. Vehicle, agent and ground station are separate processes."""

from __future__ import annotations

import signal

import hostile as H
import pytest

from hett_uav.errors import EXIT_FLIGHT_FAILED, EXIT_INTERRUPTED, EXIT_REFUSED

pytestmark = [pytest.mark.mavlink, pytest.mark.slow, pytest.mark.timeout(150)]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_interrupt_mid_flight_holds_then_writes_summary_and_picture(rig, signum):
    r = H.interrupted(rig(), signum)
    assert r["rc"] == EXIT_INTERRUPTED, r["output"]
    assert r["modes_after"][:1] == ["HOLD"] and "OFFBOARD" not in r["modes_after"]
    assert r["summary"]["outcome"] == "interrupted" and r["summary"]["exit_code"] == EXIT_INTERRUPTED
    assert r["summary"]["detail"] == f"{signal.Signals(signum).name} received"
    assert r["png"], r["output"]
    assert "Traceback" not in r["output"]


def test_simulator_killed_is_reported_within_2_s(tiny_root, tmp_path):
    r = H.simulator_killed(tiny_root, tmp_path)
    assert r["rc"] == EXIT_FLIGHT_FAILED, r["output"]
    assert r["said_after_wall_s"] < 2.0, r["output"]
    assert "the simulator (pid" in r["output"] and "killed by SIGKILL" in r["output"]
    assert r["summary"]["outcome"] == "simulator_died"
    assert "Traceback" not in r["output"]


def test_wrong_camera_port_refuses_before_arming(rig):
    r = H.wrong_camera_port(rig())
    assert r["rc"] == EXIT_REFUSED, r["output"]
    assert "pre-arm check failed: no fresh camera frame" in r["output"]
    assert not r["armed_ever"] and not r["log_dir_exists"]
    assert "Traceback" not in r["output"]
