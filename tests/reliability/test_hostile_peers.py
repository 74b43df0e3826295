"""The agent's link against hostile peers (issue 12): a forged far-future signed packet, datagram floods from
thousands of source ports, strangers listening for the agent's messages."""

from __future__ import annotations

import secrets

import hostile as H
import pytest

pytestmark = [pytest.mark.mavlink, pytest.mark.slow, pytest.mark.timeout(150)]


def test_forged_far_future_packet_does_not_lock_out_a_signed_agent(rig, tmp_path):
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(secrets.token_hex(32) + "\n")
    r = H.forged_future_packet(rig(relay=True, speedup=2.0, sim_args=["--signing-key-file", str(key_file)]),
                               key_file)
    assert r["rc"] == 0 and r["summary"]["outcome"] == "arrived", r["output"]
    assert r["summary"]["holds"] == 0, r["output"]
    assert r["positions_after"] > 50 and r["max_position_age_sim_s"] < 0.5, r["max_position_age_sim_s"]


@pytest.mark.parametrize("n", [5000, 50000])
def test_datagram_flood_from_many_ports(rig, n):
    r = H.datagram_flood(rig(speedup=5.0), n)
    assert r["rc"] == 0 and r["summary"]["outcome"] == "arrived", r["output"]
    assert r["flood"]["sent"] == n and r["flood"]["distinct_ports"] >= min(n, 5000)
    assert r["setpoint_min_rate_hz"] >= 10.0, r["setpoint_min_rate_hz"]
    assert r["strangers_heard"] == 0
    assert r["modes_in_flight"] == ["OFFBOARD", "HOLD"], r["modes_in_flight"]
    assert "Traceback" not in r["output"]


def test_min_rate_and_gap_helpers():
    times = [i * 0.01 for i in range(101)]  # 100 Hz for 1 s
    assert H.min_rate_hz(times, 0.0, 1.0, window_s=0.5) == pytest.approx(100.0, rel=0.05)
    holed = [t for t in times if not 0.4 < t < 0.7]
    assert H.min_rate_hz(holed, 0.0, 1.0, window_s=0.5) < 50.0
    assert H.max_gap_s(holed, 0.0, 1.0) == pytest.approx(0.3, abs=0.005)


def test_camera_connection_churn_does_not_starve_the_agent(rig):
    r = H.camera_churn(rig(), rate_hz=100.0, seconds=10.0)
    assert r["rc"] == 0 and r["summary"]["outcome"] == "arrived", r["output"]
    assert r["connects"] >= 200, r  # the churn really ran (a loaded box falls short of 100/s)
    assert r["camera_holds"] == [] and r["capture_failures"] == 0, (r["camera_holds"], r["errors"])
    assert r["captures"] >= 10
