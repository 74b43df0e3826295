"""The navigation frame and map on hand-made cases (the metrics: test_metrics.py)."""

import math

import numpy as np
import pytest

from hett_uav.citynav.navmap import NavFrame, NavigationMap, footprint_xy, landmark_map


def test_nav_frame_round_trips_and_orientation():
    f = NavFrame(x_min=100.0, y_max=900.0, ground_level_m=0.0)
    assert f.size_m == 410.0 and f.size_px == 240
    u, v = f.xy_to_unit(100.0 + 41.0, 900.0 - 205.0)
    assert (float(u), float(v)) == pytest.approx((0.1, 0.5))
    us, vs = f.xy_to_unit(np.array([100.0, 510.0]), np.array([900.0, 490.0]))  # arrays alike
    assert list(us) == pytest.approx([0.0, 1.0]) and list(vs) == pytest.approx([0.0, 1.0])
    x, y = f.unit_to_xy(0.1, 0.5)
    assert (float(x), float(y)) == pytest.approx((141.0, 695.0))
    col, row = f.xy_to_px(100.0 + 410.0, 900.0 - 410.0)
    assert (float(col), float(row)) == pytest.approx((240.0, 240.0))
    x, y = f.px_to_xy(12.0, 60.0)
    assert f.xy_to_px(x, y) == pytest.approx((12.0, 60.0))


def test_landmark_map_rasterises_polygons():
    f = NavFrame(0.0, 410.0, 0.0)  # 410 m / 240 px: 1.708 m per pixel
    square = [[41.0, 369.0], [82.0, 369.0], [82.0, 328.0], [41.0, 328.0]]  # u, v in [0.1, 0.2]
    m = landmark_map([square], f)
    assert m.shape == (240, 240) and m.dtype == np.float32
    rows, cols = np.nonzero(m)
    # pixels 24..47 lie inside; cv2 also fills pixels its boundary line touches (one more at most)
    assert rows.min() == 24 and rows.max() in (47, 48) and cols.min() == 24 and cols.max() in (47, 48)
    assert m.sum() == pytest.approx(24 * 24, rel=0.1)
    assert landmark_map([square], f, size=120).shape == (120, 120)


def test_navigation_map_footprints():
    corners = footprint_xy(0.0, 0.0, 0.0, 10.0)
    assert corners[0] == pytest.approx((10.0, 10.0))  # front-left of an east-facing agent: north-east
    rot = footprint_xy(0.0, 0.0, math.pi / 4, 10.0)
    assert np.linalg.norm(rot, axis=1) == pytest.approx([10 * math.sqrt(2)] * 4)
    assert rot[0] == pytest.approx((0.0, 10 * math.sqrt(2)), abs=1e-9)
    f = NavFrame(0.0, 410.0, ground_level_m=5.0)
    nm = NavigationMap(f, landmark_polygons_xy=[[[0, 410], [41, 410], [41, 369]]])
    nm.update((100.0, 300.0, 55.0, 0.0))  # 50 m above ground: 100 m x 100 m
    view_a = nm.view.copy()
    assert view_a.sum() == pytest.approx((100 * 240 / 410) ** 2, rel=0.05)
    nm.update((300.0, 100.0, 55.0, math.pi / 4))
    assert nm.view.sum() == pytest.approx(view_a.sum(), rel=0.05)  # rotation keeps the area
    assert not np.any(nm.view * view_a)
    assert nm.explored.sum() == pytest.approx(view_a.sum() + nm.view.sum(), rel=0.01)
    arr = nm.as_array()
    assert arr.shape == (3, 240, 240) and arr[2].sum() > 0
