"""Decoded maps cached as .npy (hett_uav.citynav.decoded): the same arrays and camera frames as decoding
the PNG and GeoTIFF, only for data roots inside the hett-uav cache, renewed when a source file changes."""

from __future__ import annotations

import os

import numpy as np
import pytest

from hett_uav.citynav import decoded
from hett_uav.citynav.raster import MapRaster, load_map, save_map
from hett_uav.citynav.render import Renderer

NAME = "cachetown_block_1"


def _city(root):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 255, (700, 900, 3), dtype=np.uint8)
    height = (10.0 + rng.random((700, 900)) * 30.0).astype(np.float32)
    height[:50, :80] = np.nan  # empty cells
    save_map(root, MapRaster(NAME, rgb, height, x_min=500.0, y_max=800.0, res_m=0.1, ground_level_m=10.0))
    return root


@pytest.fixture
def cache_root(tmp_path, monkeypatch):
    monkeypatch.setenv("HETT_UAV_CACHE", str(tmp_path / "cache"))
    return _city(tmp_path / "cache" / "synth-test")


POSES = [(545.0, 765.0, 60.0, 0.3), (510.0, 740.0, 15.0, -2.0), (580.0, 731.0, 150.0, 1.1), (499.0, 801.0, 30.0, 0.0)]


def test_a_cached_map_is_the_decoded_map(cache_root):
    plain = load_map(cache_root, NAME)
    first, pyramid1 = decoded.load_map_and_pyramid(cache_root, NAME)
    folder = decoded.cache_folder(cache_root, NAME)
    assert (folder / decoded.META).is_file()
    second, pyramid2 = decoded.load_map_and_pyramid(cache_root, NAME)
    assert isinstance(second.rgb, np.memmap) and all(isinstance(a, np.memmap) for a in pyramid2[0] + pyramid2[1])
    assert np.array_equal(second.rgb, plain.rgb) and np.array_equal(second.height_m, plain.height_m, equal_nan=True)
    assert (second.x_min, second.y_max, second.res_m, second.ground_level_m) == (
        plain.x_min, plain.y_max, plain.res_m, plain.ground_level_m)
    reference = Renderer(plain)
    for cached in (Renderer(first, pyramid=pyramid1), Renderer(second, pyramid=pyramid2)):
        for pose in POSES:
            a, b = reference.render(*pose), cached.render(*pose)
            assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m)


def test_a_changed_source_is_decoded_afresh_and_the_old_copy_removed(cache_root):
    decoded.load_map_and_pyramid(cache_root, NAME)
    old = decoded.cache_folder(cache_root, NAME)
    raster = load_map(cache_root, NAME)
    rgb = raster.rgb.copy()
    rgb[:100] = 0
    save_map(cache_root, MapRaster(NAME, rgb, raster.height_m, raster.x_min, raster.y_max, raster.res_m,
                                   raster.ground_level_m))
    st = os.stat(cache_root / "rgbd" / f"{NAME}.png")
    os.utime(cache_root / "rgbd" / f"{NAME}.png", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    new = decoded.cache_folder(cache_root, NAME)
    assert new != old
    fresh, _ = decoded.load_map_and_pyramid(cache_root, NAME)
    assert np.array_equal(fresh.rgb, rgb)
    assert new.is_dir() and not old.exists()


def test_a_root_outside_the_hett_uav_cache_gets_no_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HETT_UAV_CACHE", str(tmp_path / "cache"))
    root = _city(tmp_path / "my-citynav")
    assert decoded.cache_folder(root, NAME) is None
    raster, pyramid = decoded.load_map_and_pyramid(root, NAME)
    assert not isinstance(raster.rgb, np.memmap)
    assert not (root / "decoded").exists()


def test_a_damaged_cache_is_decoded_again(cache_root):
    decoded.load_map_and_pyramid(cache_root, NAME)
    folder = decoded.cache_folder(cache_root, NAME)
    (folder / "rgb0.npy").write_bytes(b"not an array")
    raster, _ = decoded.load_map_and_pyramid(cache_root, NAME)
    assert np.array_equal(raster.rgb, load_map(cache_root, NAME).rgb)
    again, _ = decoded.load_map_and_pyramid(cache_root, NAME)  # the damaged copy was replaced
    assert isinstance(again.rgb, np.memmap) and np.array_equal(again.rgb, raster.rgb)
