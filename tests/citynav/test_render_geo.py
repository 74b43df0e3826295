"""Renderer orientation on a raster with known marks, and the geodetic frames."""

import math

import numpy as np
import pytest
from pyproj import Geod

from hett_uav.citynav.geo import GeoAnchor, MapGeo, MapNed, NedFrame, default_anchor, heading_to_yaw, yaw_to_heading
from hett_uav.citynav.raster import MapRaster
from hett_uav.citynav.render import DEPTH_SIZE, RGB_SIZE, Renderer

GROUND = 5.0


@pytest.fixture(scope="module")
def marked():
    """100 m x 100 m, x 0..100, y 0..100; red 10 m east of the centre, blue 10 m north, a 10 m block in the south."""
    n = 1000
    rgb = np.full((n, n, 3), 100, np.uint8)
    height = np.full((n, n), GROUND, np.float32)

    def rc(x, y):
        return int((100.0 - y) / 0.1), int(x / 0.1)

    def paint(x, y, colour, half=10):
        r, c = rc(x, y)
        rgb[r - half:r + half, c - half:c + half] = colour

    paint(60, 50, (255, 0, 0))  # east
    paint(50, 60, (0, 0, 255))  # north
    paint(50, 69, (0, 255, 0), half=3)  # 19 m north
    paint(50, 71.5, (255, 255, 0), half=3)  # 21.5 m north
    r0, c0 = rc(45, 35)
    height[r0:r0 + 100, c0:c0 + 100] = GROUND + 10.0  # block x 45..55, y 25..35
    return Renderer(MapRaster("marked_block_1", rgb, height, 0.0, 100.0, 0.1, GROUND))


def _where(img, colour):
    mask = np.all(np.abs(img.astype(int) - np.array(colour)) < 40, axis=-1)
    if not mask.any():
        return None
    rows, cols = np.nonzero(mask)
    return rows.mean() / img.shape[0], cols.mean() / img.shape[1]  # fractional (row, col)


def test_image_top_is_heading_and_left_is_agents_left(marked):
    obs = marked.render(50.0, 50.0, GROUND + 20.0, 0.0)  # facing east, 20 m above ground
    assert obs.rgb.shape == (RGB_SIZE, RGB_SIZE, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth_m.shape == (DEPTH_SIZE, DEPTH_SIZE) and obs.depth_m.dtype == np.float32
    r, c = _where(obs.rgb, (255, 0, 0))  # east = ahead = top centre
    assert r == pytest.approx(0.25, abs=0.03) and c == pytest.approx(0.5, abs=0.03)
    r, c = _where(obs.rgb, (0, 0, 255))  # north = left of an east-facing agent = left centre
    assert r == pytest.approx(0.5, abs=0.03) and c == pytest.approx(0.25, abs=0.03)
    obs = marked.render(50.0, 50.0, GROUND + 20.0, math.pi / 2)  # facing north
    r, c = _where(obs.rgb, (0, 0, 255))
    assert r == pytest.approx(0.25, abs=0.03) and c == pytest.approx(0.5, abs=0.03)
    r, c = _where(obs.rgb, (255, 0, 0))  # east is on the right
    assert r == pytest.approx(0.5, abs=0.03) and c == pytest.approx(0.75, abs=0.03)


def test_footprint_half_side_is_altitude_above_ground(marked):
    obs = marked.render(50.0, 50.0, GROUND + 20.0, math.pi / 2)
    assert _where(obs.rgb, (0, 255, 0)) is not None  # 19 m ahead: inside the 20 m half-side
    assert _where(obs.rgb, (255, 255, 0)) is None  # 21.5 m ahead: outside
    obs = marked.render(50.0, 50.0, GROUND + 25.0, math.pi / 2)
    assert _where(obs.rgb, (255, 255, 0)) is not None


def test_depth_is_z_minus_height_and_zero_outside(marked):
    z = GROUND + 20.0
    obs = marked.render(50.0, 30.0, z, 0.0)  # over the 10 m block
    d = obs.depth_m
    assert d[DEPTH_SIZE // 2, DEPTH_SIZE // 2] == pytest.approx(z - (GROUND + 10.0))
    assert d[5, 5] == pytest.approx(z - GROUND)
    obs = marked.render(5.0, 50.0, z, math.pi)  # facing west at the west edge: the top 15 m is off the map
    assert np.all(obs.depth_m[:DEPTH_SIZE // 4 - 2] == 0.0)
    assert np.all(obs.rgb[:RGB_SIZE // 4 - 2] == 0)
    assert np.all(obs.depth_m[DEPTH_SIZE // 2:] == pytest.approx(z - GROUND))


def test_geo_round_trips_within_a_millimetre():
    for name in ("birmingham_block_1", "cambridge_block_7"):
        geo = MapGeo(default_anchor(name))
        for x, y, z in [(0.0, 0.0, 0.0), (812.3, -455.1, 37.2), (-1999.0, 2001.5, 120.0)]:
            back = geo.wgs84_to_xy(*geo.xy_to_wgs84(x, y, z))
            assert math.dist(back, (x, y, z)) < 1e-3
        ned = MapNed(geo, 300.0, 200.0, 40.0)
        n, e, d = ned.xy_to_ned(350.0, 180.0, 90.0)
        assert (n, e, d) == pytest.approx((-20.0, 50.0, -50.0), abs=0.05)
        assert math.dist(ned.ned_to_xy(n, e, d), (350.0, 180.0, 90.0)) < 1e-3
    home = NedFrame(52.2, 0.12, 10.0)
    lat, lon, alt = home.ned_to_wgs84(1234.5, -987.6, -55.0)
    assert math.dist(home.wgs84_to_ned(lat, lon, alt), (1234.5, -987.6, -55.0)) < 1e-3
    assert yaw_to_heading(0.0) == pytest.approx(math.pi / 2)  # east
    assert heading_to_yaw(yaw_to_heading(2.5)) == pytest.approx(2.5)


def test_local_distances_match_the_ellipsoid_over_two_km():
    geod = Geod(ellps="WGS84")
    geo = MapGeo(GeoAnchor(52.4775, -1.9020, 0.0))
    pairs = [((0.0, 0.0), (2000.0, 0.0)), ((-1000.0, -1000.0), (1000.0, 1000.0)), ((500.0, -900.0), (-700.0, 800.0))]
    for a, b in pairs:
        la, lo, _ = geo.xy_to_wgs84(*a)
        lb, lob, _ = geo.xy_to_wgs84(*b)
        _, _, d_ellipsoid = geod.inv(lo, la, lob, lb)
        assert abs(math.dist(a, b) - d_ellipsoid) / d_ellipsoid < 1e-3


def test_pyramid_max_pool_is_the_2x2_maximum():
    import numpy as np

    from hett_uav.citynav.render import _max_pool2

    a = np.random.default_rng(0).random((7, 9)).astype(np.float32)
    want = np.array([[a[2 * r: 2 * r + 2, 2 * c: 2 * c + 2].max() for c in range(4)] for r in range(3)])
    assert np.array_equal(_max_pool2(a), want)
