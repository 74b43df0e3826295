"""Camera frames against the renderer, the wire format's error paths, clock, params and determinism."""

from __future__ import annotations

import math
import socket
import struct
import threading

import numpy as np
import pytest

from hett_uav.citynav.render import Renderer
from hett_uav.onboard.camera import CameraClient, CameraError
from sim_bridge import camera as server_mod
from sim_bridge.clock import ClockError, SimClock
from sim_bridge.commander import Commander, Mode
from sim_bridge.params import ParamError, ParamStore, decode_value, encode_value
from sim_bridge.vehicle import SimVehicle, VehicleConfig


def test_wire_sizes_are_the_documented_ones():
    from hett_uav import wire

    assert (wire.CAMERA_REQUEST_SIZE, wire.CAMERA_RESPONSE_SIZE) == (8, 92)  # docs/camera-protocol.md


@pytest.mark.mavlink
def test_frame_matches_renderer_at_reported_pose(make_vehicle, raster):
    from sim_helpers import nan7

    v, g = make_vehicle(speedup=10, camera=True)
    g.wait_armable()
    g.set_param("MIS_TAKEOFF_ALT", 30.0)
    assert g.command(400, 1) == 0 and g.command(22, *nan7()) == 0
    g.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 10000, 30)
    ref = Renderer(raster)
    with CameraClient(*v.endpoints["camera"]) as cam:
        frames = [cam.capture(timeout_s=10) for _ in range(3)]
    assert [f.seq for f in frames] == sorted({f.seq for f in frames})
    assert frames[0].capture_time_s < frames[-1].capture_time_s
    for f in frames:
        obs = ref.render(f.x_m, f.y_m, f.z_m, f.yaw_rad)
        assert f.rgb.shape == (224, 224, 3) and f.depth_m.shape == (256, 256) and f.depth_m.dtype == np.float32
        np.testing.assert_array_equal(f.rgb, obs.rgb)
        np.testing.assert_array_equal(f.depth_m, obs.depth_m)
        lat, lon, alt = v.config.world.geo.xy_to_wgs84(f.x_m, f.y_m, f.z_m)
        assert (f.lat_deg, f.lon_deg, f.alt_amsl_m) == pytest.approx((lat, lon, alt))
    assert frames[-1].z_m - raster.ground_level_m > 10.0
    assert frames[-1].depth_m.max() > 10.0


def _fake_server(reply: bytes):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def serve():
        conn, _ = srv.accept()
        conn.recv(8)
        conn.sendall(reply)
        conn.close()
        srv.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return srv.getsockname()[1], t


@pytest.mark.parametrize("reply, problem", [
    (b"XXXX" + bytes(88), "bad magic"),
    (struct.pack(server_mod.RESPONSE_FMT, b"HCFR", 9, 0, 0, *([0.0] * 8), 0, 0, 0, 0, 0, 0, 0), "version"),
    (server_mod.encode_frame(1, (0.0,) * 8, np.zeros((224, 224, 3), np.uint8), np.zeros((256, 256), np.float32))[:5000],
     "short frame"),
    (server_mod.encode_error(2, "boom"), "render failed: boom"),
    (b"HCFR", "short frame"),
])
def test_client_reports_bad_or_short_data(reply, problem):
    port, t = _fake_server(reply)
    with pytest.raises(CameraError, match=problem):
        CameraClient("127.0.0.1", port).capture(timeout_s=5)
    t.join(timeout=5)


def test_client_refuses_bad_port_and_unreachable():
    with pytest.raises(CameraError, match="port"):
        CameraClient("127.0.0.1", 0)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(CameraError, match="cannot connect"):
        CameraClient("127.0.0.1", port).capture(timeout_s=1)


def test_clock_steps_and_validation():
    c = SimClock(speedup=None, dt_s=0.02)
    for _ in range(50):
        c.tick()
    assert c.now_s == pytest.approx(1.0) and c.time_boot_ms == 1000
    with pytest.raises(ClockError):
        SimClock(speedup=0)
    with pytest.raises(ClockError):
        SimClock(dt_s=1.0)


def test_params_encoding_and_ranges():
    p = ParamStore()
    d = p.definition("NAV_DLL_ACT")
    wire, ptype = encode_value(d, 3)
    assert ptype == 6 and decode_value(d, wire, ptype) == 3.0
    assert decode_value(p.definition("MPC_XY_CRUISE"), 4.5, 9) == 4.5
    assert decode_value(d, 2.0, 6) == 2.0  # a C-cast int from a ground station
    assert decode_value(d, 2.0, 9) == 2.0
    with pytest.raises(ParamError, match="outside"):
        p.set("MPC_XY_CRUISE", 100)
    with pytest.raises(ParamError, match="not one of"):
        p.set("GF_ACTION", 4)
    with pytest.raises(ParamError, match="unknown"):
        p.set("NOPE", 1)


def _scripted_flight(world, seed: int, wind: float = 4.0, gps: float = 1.0):
    cfg = VehicleConfig(world=world, speedup=None, seed=seed, api_port=None, gcs_port=None,
                        params={"SIM_WIND_SPD": wind, "SIM_GPS_NOISE": gps, "MIS_TAKEOFF_ALT": 10.0})
    v = SimVehicle(cfg)
    v.trace = []
    c: Commander = v.commander
    v.run_steps(60)
    assert c.arm()[0] == 0
    assert c.command(22, [math.nan] * 7)[0] == 0
    v.run_steps(400)
    lat, lon, alt = world.geo.xy_to_wgs84(world.centre_xy[0] + 30, world.centre_xy[1] + 20, world.ground_level_m + 15)
    assert c.command(192, [-1, 1, 0, math.nan, lat, lon, alt])[0] == 0
    v.run_steps(1000)
    assert c.command(21, [0] * 7)[0] == 0
    v.run_steps(2000)
    assert not c.armed and c.mode == Mode.HOLD
    return np.array(v.trace)


def test_same_seed_same_trajectory(world):
    a = _scripted_flight(world, seed=7)
    b = _scripted_flight(world, seed=7)
    c = _scripted_flight(world, seed=8)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.05
    # the goto was flown: the trace passes near the target despite wind and GPS noise
    d = np.hypot(a[:, 1] - world.centre_xy[0] - 30, a[:, 2] - world.centre_xy[1] - 20)
    assert d.min() < 3.0


def test_gps_noise_moves_the_estimate_not_the_truth(world):
    from sim_bridge import telemetry as T

    cfg = VehicleConfig(world=world, speedup=None, seed=1, api_port=None, gcs_port=None,
                        params={"SIM_GPS_NOISE": 2.0})
    v = SimVehicle(cfg)
    v.run_steps(500)
    c = v.commander
    ex, ey, ez = c.estimated_xyz()
    s = c.state
    assert s.on_ground and not c.armed
    assert math.hypot(ex - s.x_m, ey - s.y_m) > 0.05  # the estimate wanders; the parked vehicle does not
    snap = T.snapshot(c)
    assert (snap.lat_deg, snap.lon_deg) == pytest.approx(world.geo.xy_to_wgs84(ex, ey, ez)[:2], abs=1e-9)
    assert v.true_pose()[1:3] == (s.x_m, s.y_m)
