import os
import signal
import subprocess
import sys
import textwrap

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from hett_uav.onboard.logs import DecisionLog, TlogWriter, read_jsonl  # noqa: E402

WRITER = textwrap.dedent("""
    import os, sys, time
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil
    from hett_uav.onboard.logs import DecisionLog, TlogWriter
    tlog, dec = TlogWriter(sys.argv[1]), DecisionLog(sys.argv[2])
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    for i in range(200):
        msg = mav.statustext_encode(6, f"record {i}".encode())
        msg.pack(mav)
        tlog.on_message(msg, True)
        dec.record("decision", step=i)
    print("written", flush=True)
    time.sleep(60)
""")


def test_logs_survive_kill_9(tmp_path):
    tlog, dec = tmp_path / "f.tlog", tmp_path / "d.jsonl"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tlog), str(dec)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        proc.stdout.close()
    assert [r["step"] for r in read_jsonl(dec)] == list(range(200))
    log = mavutil.mavlink_connection(str(tlog))
    texts = []
    while (m := log.recv_match(type="STATUSTEXT")) is not None:
        texts.append(m.text)
    log.close()
    assert texts == [f"record {i}" for i in range(200)]


def test_torn_last_line_is_ignored(tmp_path):
    log = DecisionLog(tmp_path / "d.jsonl")
    log.record("decision", step=0)
    log.close()
    with open(tmp_path / "d.jsonl", "a") as f:
        f.write('{"kind": "decision", "st')
    assert [r["step"] for r in read_jsonl(tmp_path / "d.jsonl")] == [0]


def test_tlog_timestamps_are_mavutil_format(tmp_path):
    w = TlogWriter(tmp_path / "x.tlog")
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = mav.heartbeat_encode(18, 8, 0, 0, 4)
    msg.pack(mav)
    w.on_message(msg)
    w.close()
    log = mavutil.mavlink_connection(str(tmp_path / "x.tlog"))
    m = log.recv_match(type="HEARTBEAT")
    import time
    assert m is not None and abs(m._timestamp - time.time()) < 60
    log.close()


def test_tlog_is_stamped_in_vehicle_time(tmp_path):
    import pytest

    """At speedup 5, 20 s of vehicle time span 20 s of the .tlog (mavflighttime reads these stamps)."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink


    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tlog = TlogWriter(tmp_path / "f.tlog", speedup=5.0)
    for boot_ms in (1000, 11000, 21000):
        msg = mavlink.MAVLink_global_position_int_message(boot_ms, 0, 0, 0, 0, 0, 0, 0, 0)
        msg.pack(enc)
        tlog.on_message(msg, False)
    tlog.close()
    log = mavutil.mavlink_connection(str(tmp_path / "f.tlog"))
    stamps = []
    while (m := log.recv_match()) is not None:
        stamps.append(m._timestamp)
    log.close()
    assert len(stamps) == 3 and stamps[2] - stamps[0] == pytest.approx(20.0, abs=0.01)
