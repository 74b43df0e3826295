"""Accelerated time (a whole flight's CPU cost per sim second, its pacing) and `hett-uav sim` as its own process."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time

import cv2
import pytest
import tifffile
from sim_helpers import Gcs, free_port, make_raster, nan7, thread_cpu_s

from hett_uav.citynav.mapinfo import write_bounds_csv

pytestmark = pytest.mark.mavlink


def test_takeoff_fly_land_costs_under_a_twentieth_cpu_second_per_sim_second(make_vehicle):
    """A whole flight asked at 50x. Its speed is judged by the CPU time the vehicle's thread used: one sim
    second must cost under 1/20 s of one core, so a machine that gives the vehicle a core runs it >= 20x;
    the wall-clock ratio depends on the load beside it (bench/bench_sim_speedup.py measures it)."""
    v, g = make_vehicle(speedup=50, params={"MIS_TAKEOFF_ALT": 10.0})
    geo, (cx, cy) = v.config.world.geo, v.config.world.centre_xy
    wall0, sim0, cpu0 = time.monotonic(), v.clock.now_s, thread_cpu_s(v._thread)
    g.wait_armable(30)
    assert g.command(400, 1) == 0 and g.command(22, *nan7()) == 0
    g.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 9500, 30)
    lat, lon, _ = geo.xy_to_wgs84(cx + 60, cy + 40, 0)
    assert g.command_int(192, 6, [-1, 1, 0, math.nan], int(lat * 1e7), int(lon * 1e7), 10.0) == 0
    g.wait("GLOBAL_POSITION_INT", lambda m: abs(m.lat / 1e7 - lat) < 3e-6 and abs(m.lon / 1e7 - lon) < 5e-6, 30)
    assert g.command(21) == 0
    g.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and not m.base_mode & 128, 60)
    sim_s, wall_s, cpu_s = v.clock.now_s - sim0, time.monotonic() - wall0, thread_cpu_s(v._thread) - cpu0
    assert sim_s > 30.0  # a real flight: climb, 72 m cruise, descent
    assert sim_s / cpu_s >= 20.0, f"{sim_s:.1f} sim s cost {cpu_s:.2f} s of the vehicle thread's CPU"
    # paced, never faster than asked: a clock that fell behind catches up by at most max_lag_wall_s
    assert sim_s <= 50.0 * (wall_s + v.clock.max_lag_wall_s) + v.clock.dt_s, f"{sim_s:.1f} sim s in {wall_s:.2f} s"


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("citynav")
    (root / "cityrefer").mkdir()
    (root / "cityrefer" / "objects.json").write_text("{}")
    r = make_raster(600)
    # rasters written directly (plain TIFF + the root's bounds.csv), not via save_map: see the report
    (root / "rgbd").mkdir()
    cv2.imwrite(str(root / "rgbd" / f"{r.name}.png"), cv2.cvtColor(r.rgb, cv2.COLOR_RGB2BGR))
    tifffile.imwrite(root / "rgbd" / f"{r.name}.tif", r.height_m)
    write_bounds_csv(root / "rgbd" / "bounds.csv", {r.name: r.bounds_record()})
    return root


def _start_cli(args, env=None):
    cmd = [sys.executable, "-m", "hett_uav.cli", "sim", *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_cli_prints_endpoints_and_serves_mavlink_and_camera(data_root):
    from hett_uav.onboard.camera import CameraClient

    port = free_port()
    proc = _start_cli(["--data", str(data_root), "--map", "birmingham_block_99", "--start=-65,75,1.57",
                       "--speedup", "5", "--api-port", str(port), "--gcs-port", "0", "--camera-port", "0",
                       "--seed", "3"])
    g = Gcs(port)
    try:
        lines = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line.strip())
            if line.startswith("sim ready"):
                break
        assert lines and lines[-1] == "sim ready", (lines, proc.poll())
        api = next(ln for ln in lines if ln.startswith("mavlink-api "))
        assert f"-> udp 127.0.0.1:{port}" in api
        cam = next(ln for ln in lines if ln.startswith("camera "))
        cam_port = int(re.search(r"127\.0\.0\.1:(\d+)", cam).group(1))
        hb = g.wait_heartbeat(15)
        assert hb.autopilot == 12
        with CameraClient("127.0.0.1", cam_port) as c:
            f = c.capture(10)
        assert (f.x_m, f.y_m) == pytest.approx((-65.0, 75.0)) and f.yaw_rad == pytest.approx(1.57)
        assert f.rgb.shape == (224, 224, 3)
    finally:
        g.close()
        proc.terminate()
        try:
            rc = proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait(timeout=5)
    assert rc == 0


@pytest.mark.parametrize("args, problem", [
    (["--start", "1"], "x,y or x,y,yaw_rad"),
    (["--start", "900,0,0"], "outside map"),
    (["--map", "cambridge_block_77"], "cambridge_block_77"),
])
def test_cli_bad_input_exits_2_with_a_message(data_root, args, problem):
    base = ["--data", str(data_root), "--map", "birmingham_block_99", "--api-port", "0", "--gcs-port", "0",
            "--no-camera"]
    proc = _start_cli(base + args)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert problem in err
