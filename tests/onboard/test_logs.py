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


def test_flight_png_has_scale_bar_north_arrow_landmark_outline_and_legend_beside_the_map(tmp_path):
    import cv2
    import numpy as np

    from hett_uav.citynav.mapinfo import MapBounds
    from hett_uav.citynav.raster import write_rgb_png
    from hett_uav.onboard.logs import FLIGHT_MARKS, draw_flight_png, nice_scale_m

    write_rgb_png(tmp_path / "m.png", np.full((400, 400, 3), 120, np.uint8))
    bounds = MapBounds("m", 0.0, 0.0, 200.0, 200.0, 400, 400, 0.0)
    outline = [[40.0, 40.0], [80.0, 40.0], [80.0, 80.0], [40.0, 80.0]]
    decisions = [{"stage": "coarse", "goal_xy_map": [150.0, 150.0], "target_xy_map": [120.0, 120.0, 50.0]}]
    draw_flight_png(tmp_path / "f.png", tmp_path / "m.png", bounds, [(100.0, 100.0), (120.0, 120.0)], decisions,
                    (100.0, 100.0), (150.0, 150.0), title="HETT: to the hall",
                    landmarks=[("Merton Hall", outline)], caption=["ended: arrived"])
    img = cv2.imread(str(tmp_path / "f.png"))
    assert img.shape[0] == 400 and img.shape[1] > 400 + 200  # the legend is a panel beside the map
    blue = np.array(FLIGHT_MARKS["grounded landmark"], np.uint8)
    assert (img[:, :400] == blue).all(axis=2).sum() > 100  # the landmark's outline on the map
    assert (img[360:, :60] == 255).all(axis=2).sum() > 20  # the white scale bar at the bottom left
    assert (img[:80, 340:400] == 255).all(axis=2).sum() > 20  # the white north arrow at the top right
    red = np.array(FLIGHT_MARKS["target, 20 m radius"], np.uint8)
    assert (img[:, 400:] == red).all(axis=2).sum() > 10  # the target's legend entry, in the panel
    assert nice_scale_m(200.0) == 20.0 and nice_scale_m(400.0) == 50.0 and nice_scale_m(1000.0) == 200.0


def test_the_flight_picture_keeps_its_orthophoto_for_the_next_flight_and_is_the_same(tmp_path):
    """With the map's decoded folder given, the dimmed, scaled orthophoto is kept there; a picture drawn
    from it is byte for byte the picture drawn from the PNG."""
    import numpy as np

    from hett_uav.citynav.mapinfo import MapBounds
    from hett_uav.citynav.raster import write_rgb_png
    from hett_uav.onboard.logs import draw_flight_png

    rng = np.random.default_rng(1)
    write_rgb_png(tmp_path / "m.png", rng.integers(0, 255, (1500, 1300, 3), dtype=np.uint8))
    bounds = MapBounds("m", 0.0, 0.0, 130.0, 150.0, 1300, 1500, 0.0)
    folder = tmp_path / "decoded"
    folder.mkdir()
    args = ([(10.0, 10.0), (60.0, 90.0)], [{"stage": "coarse", "goal_xy_map": [70.0, 100.0]}], (10.0, 10.0),
            (70.0, 100.0))
    draw_flight_png(tmp_path / "plain.png", tmp_path / "m.png", bounds, *args, title="t")
    draw_flight_png(tmp_path / "first.png", tmp_path / "m.png", bounds, *args, title="t", cache=folder)
    assert (folder / "report1200.npy").is_file()
    (tmp_path / "m.png").unlink()  # the second picture must come from the kept copy
    draw_flight_png(tmp_path / "second.png", tmp_path / "m.png", bounds, *args, title="t", cache=folder)
    plain = (tmp_path / "plain.png").read_bytes()
    assert (tmp_path / "first.png").read_bytes() == plain == (tmp_path / "second.png").read_bytes()
