"""`hett-uav camera --follow`: frames rendered at the pose another autopilot reports, stamped in its clock.

The autopilot here is sim_bridge itself (its ground-station link), so the follower's frames can be held
against the vehicle's own camera: same pose, same pixels, capture time in the vehicle's time_boot_ms."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from sim_helpers import free_port

from hett_uav.onboard.camera import CameraClient, CameraError
from sim_bridge.follow import FollowCamera, PoseFollower
from sim_bridge.vehicle import SimVehicle, VehicleConfig


@pytest.fixture
def vehicle_to(world):
    made = []

    def make(port: int) -> SimVehicle:
        v = SimVehicle(VehicleConfig(world=world, speedup=5.0, api_port=None, gcs_port=port, camera_port=0,
                                     start_x_m=20.0, start_y_m=-30.0, start_yaw_rad=0.7))
        made.append(v)
        v.start()
        return v

    yield make
    for v in made:
        v.stop()


def test_follow_camera_matches_the_vehicles_own(world, vehicle_to):
    port = free_port()
    with FollowCamera(world, f"udpin:127.0.0.1:{port}") as cam:
        v = vehicle_to(port)
        cam.follower.wait_pose(10.0)
        v.wait_sim(10.0 - v.clock.now_s)  # a stamp from any clock but the vehicle's would be seconds off
        with CameraClient(*cam.local_address) as ext, CameraClient(*v.endpoints["camera"]) as own:
            a, b = ext.capture(5.0), own.capture(5.0)
    assert cam.follower.target_system == 1
    assert abs(a.x_m - b.x_m) < 1.0 and abs(a.y_m - b.y_m) < 1.0 and abs(a.z_m - b.z_m) < 0.5
    assert abs(a.yaw_rad - b.yaw_rad) < 0.02
    # the position's time_boot_ms: a little older than the vehicle's now (a loaded machine delays it)
    assert b.capture_time_s > 8.0 and 0.0 <= b.capture_time_s - a.capture_time_s < 3.0
    # GPS noise moves the reported pose by centimetres: the views are the same to a few percent
    assert np.mean(np.abs(a.rgb.astype(int) - b.rgb.astype(int))) < 12.0


def test_follower_asks_for_its_streams(world, vehicle_to):
    port = free_port()
    follower = PoseFollower(f"udpin:127.0.0.1:{port}", world.geo, stream_hz=40.0)
    try:
        v = vehicle_to(port)
        follower.wait_pose(10.0)
        v.wait_sim(5.0)  # its stream request has been answered
        n0, sim0 = follower.positions_received, v.clock.now_s
        v.wait_sim(5.0)
        rate_hz = (follower.positions_received - n0) / (v.clock.now_s - sim0)  # per sim second: load-proof
    finally:
        follower.close()
    # the GCS link streams GLOBAL_POSITION_INT at 5 Hz by default; the follower asked for 40 Hz
    assert rate_hz > 20, rate_hz
    assert v.stats()["links"]["gcs"]["received"] > 0


def test_no_pose_yet_is_a_clear_refusal(world):
    with FollowCamera(world, f"udpin:127.0.0.1:{free_port()}") as cam:
        with CameraClient(*cam.local_address) as c, pytest.raises(CameraError, match="no GLOBAL_POSITION_INT"):
            c.capture(5.0)


def test_print_home_is_the_map_point_on_the_ground(tmp_path):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent.parent / "onboard"))
    from tinycity import GROUND_M, MAP, make_tiny_city

    from hett_uav.citynav.geo import MapGeo, default_anchor

    root = make_tiny_city(tmp_path)
    out = subprocess.run([sys.executable, "-m", "hett_uav.cli", "camera", "--print-home", "--data", str(root),
                          "--map", MAP, "--start", "1100,2150"], capture_output=True, text=True, check=True)
    lat, lon, alt = (float(v) for v in out.stdout.strip().split(","))
    x, y, z = MapGeo(default_anchor(MAP)).wgs84_to_xy(lat, lon, alt)
    assert (x, y, z) == pytest.approx((1100.0, 2150.0, GROUND_M), abs=0.01)
    bad = subprocess.run([sys.executable, "-m", "hett_uav.cli", "camera", "--print-home", "--data", str(root),
                          "--map", MAP, "--start", "0,0"], capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "outside" in bad.stderr and "Traceback" not in bad.stderr
