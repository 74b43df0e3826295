"""Format round trips, the hand-made tiny root loading through the dataset, and malformed files."""

import json
import math

import numpy as np
import pytest

from hett_uav.citynav.dataset import CityNavDataset, polygon_area_m2
from hett_uav.citynav.formats import (
    Description,
    load_descriptions,
    load_episodes,
    load_objects,
    save_descriptions,
    save_episodes,
    save_objects,
)
from hett_uav.citynav.layout import DataRoot
from hett_uav.citynav.raster import load_map, read_height_tif
from hett_uav.errors import DataRootError, FormatError

from .conftest import B_X_MIN, B_Y_MAX, GROUND, MAP_A, MAP_B, X_MIN, Y_MAX


def test_round_trips(tiny_root, tmp_path):
    root = DataRoot(tiny_root)
    for refined in (False, True):
        eps = load_episodes(root.episodes_path("train_seen", refined=refined))
        save_episodes(tmp_path / "eps.json", eps)
        again = load_episodes(tmp_path / "eps.json")
        assert [e.to_json() for e in again] == [e.to_json() for e in eps]
        assert json.loads((tmp_path / "eps.json").read_text()) == json.loads(
            root.episodes_path("train_seen", refined=refined).read_text())
    objs = load_objects(root.objects_path)
    save_objects(tmp_path / "objects.json", objs)
    assert json.loads((tmp_path / "objects.json").read_text()) == json.loads(root.objects_path.read_text())
    descs = load_descriptions(root.descriptions_path)
    save_descriptions(tmp_path / "d.json", descs)
    assert load_descriptions(tmp_path / "d.json") == descs
    assert isinstance(descs[MAP_A][7][3], Description)


def test_tiny_root_loads_through_dataset(tiny_root):
    ds = CityNavDataset(tiny_root, refined=True)
    assert ds.map_names() == [MAP_A, MAP_B]
    assert ds.splits() == ["train_seen", "val_seen"]
    eps = ds.episodes("train_seen")
    assert len(eps) == 5  # the refined set dropped the deletion
    six = [e for e in eps if len(e.trajectory[0]) == 6]
    assert six and six[0].start_pose()[3] == 0.0
    assert six[0].poses()[1][3] == pytest.approx(-math.pi / 4)
    assert ds.difficulty_of(ds.episodes("val_seen")[1]) == "medium"
    assert ds.difficulty_of(eps[0]) is None  # no difficulty files for train_seen
    assert ds.target(eps[0]).object_type == "Car"
    # refined descriptions come from processed_citynav/ and the instruction from the episode
    ep1 = next(e for e in eps if e.description_index == 1)
    assert ds.landmark_phrases(ep1) == ["Merton Hall", "One Stop"]
    assert [o.id for o in ds.landmarks_for(ep1)] == [1, 3]  # the larger "Merton Hall" polygon is kept
    assert "Merton Hall" in ds.instruction(ep1)
    # the original set reads cityrefer's phrases
    orig = CityNavDataset(tiny_root, refined=False)
    ep1o = next(e for e in orig.episodes("train_seen") if e.description_index == 1)
    assert orig.landmark_phrases(ep1o) == []
    ep2o = next(e for e in orig.episodes("train_seen") if e.description_index == 2)
    assert [o.name for o in orig.landmarks_for(ep2o)] == ["One Stop"]  # "One Stpo": nearest, no threshold
    assert orig.match_landmark(MAP_A, "parking lot").name in ("One Stop", "Merton Hall")
    assert polygon_area_m2([[0, 0], [2, 0], [2, 3], [0, 3]]) == 6.0


def test_float64_geotiff_with_gdal_tags(tiny_root):
    arr, transform = read_height_tif(DataRoot(tiny_root).height_path(MAP_A))
    assert arr.dtype == np.float32 and arr.shape == (800, 800)
    assert (transform.x_min, transform.y_max, transform.res_m) == pytest.approx((X_MIN, Y_MAX, 0.1))
    raster = load_map(tiny_root, MAP_A)
    assert raster.bounds == pytest.approx((X_MIN, Y_MAX - 80, X_MIN + 80, Y_MAX))
    assert raster.ground_level_m == GROUND
    assert math.isnan(raster.height_m[0, 0])
    assert raster.height_at(1020.0, 2067.0) == pytest.approx(GROUND + 20.0)
    row, col = (int(round(float(v))) for v in raster.xy_to_rc(1060.0, 2015.0))
    assert tuple(raster.rgb[row, col]) == (220, 20, 20)  # the red car, read back in RGB order


def test_raster_without_transform_uses_bounds_table(tiny_root):
    _, transform = read_height_tif(DataRoot(tiny_root).height_path(MAP_B))
    assert transform is None
    raster = load_map(tiny_root, MAP_B)
    assert (raster.x_min, raster.y_max) == (B_X_MIN, B_Y_MAX)
    assert raster.ground_level_m == 3.0


def test_raster_cache_is_lazy_and_bounded(tiny_root):
    ds = CityNavDataset(tiny_root, max_cached_maps=1)
    assert not ds._rasters
    a = ds.raster(MAP_A)
    assert ds.raster(MAP_A) is a
    ds.raster(MAP_B)
    assert list(ds._rasters) == [MAP_B]
    assert ds.renderer(MAP_B) is ds.renderer(MAP_B)


def _bad(tmp_path, name, data):
    p = tmp_path / name
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


def test_malformed_files_name_file_index_field(tiny_root, tmp_path):
    good = json.loads(DataRoot(tiny_root).episodes_path("train_seen").read_text())
    recs = [dict(r) for r in good]
    recs[2]["trajectory"] = [[1.0, 2.0, 3.0, 4.0]]
    p = _bad(tmp_path, "eps.json", recs)
    with pytest.raises(FormatError) as e:
        load_episodes(p)
    assert e.value.index == 2 and e.value.field == "trajectory[0]" and str(p) in str(e.value)
    recs = [dict(r) for r in good]
    del recs[1]["dist_marker_to_target"]
    with pytest.raises(FormatError, match=r"record 1: field 'dist_marker_to_target': missing"):
        load_episodes(_bad(tmp_path, "eps2.json", recs))
    recs = [dict(r) for r in good]
    recs[0]["object_ids"] = ["7"]
    with pytest.raises(FormatError, match="record 0: field 'object_ids'"):
        load_episodes(_bad(tmp_path, "eps3.json", recs))
    with pytest.raises(FormatError, match="not valid JSON"):
        load_episodes(_bad(tmp_path, "eps4.json", "[{"))
    objs = json.loads(DataRoot(tiny_root).objects_path.read_text())
    objs[MAP_A]["3"]["object_type"] = "Tree"
    with pytest.raises(FormatError) as e:
        load_objects(_bad(tmp_path, "objects.json", objs))
    assert e.value.index == f"{MAP_A}/3" and e.value.field == "object_type"
    descs = {MAP_A: {"7": [{"target": "car", "landmarks": "One Stop"}]}}
    with pytest.raises(FormatError) as e:
        load_descriptions(_bad(tmp_path, "d.json", descs))
    assert e.value.index == f"{MAP_A}/7/0" and e.value.field == "landmarks"


def test_missing_split_is_a_clear_error(tiny_root):
    ds = CityNavDataset(tiny_root)
    with pytest.raises(DataRootError, match="citynav_test_unseen.json"):
        ds.episodes("test_unseen")
    with pytest.raises(DataRootError, match="does not exist"):
        CityNavDataset(tiny_root / "nope")


def test_write_height_tif_round_trip(tmp_path):
    from hett_uav.citynav.raster import write_height_tif

    h = np.arange(12, dtype=np.float64).reshape(3, 4)
    h[0, 0] = np.nan
    write_height_tif(tmp_path / "h.tif", h, 5.0, 9.0, 0.1, dtype=np.float64)
    arr, t = read_height_tif(tmp_path / "h.tif")
    assert (t.x_min, t.y_max) == (5.0, 9.0) and math.isnan(arr[0, 0]) and arr[2, 3] == 11.0


def test_episode_ref_and_episode_at(tiny_root, tmp_path):
    """`--episode` of fly and camera: SPLIT:N or demo; a missing episode or a contradicting map is refused."""
    import argparse
    import shutil

    from hett_uav.citynav.layout import DEMO, episode_ref
    from hett_uav.errors import HettError

    assert episode_ref("val_seen:2") == ("val_seen", 2) and episode_ref("demo") == (DEMO, -1)
    for bad in ("val_seen", ":2", "val_seen:x", "val_seen:1.5"):
        with pytest.raises(argparse.ArgumentTypeError, match="SPLIT:N"):
            episode_ref(bad)
    ds = CityNavDataset(tiny_root)
    split, n, ep = ds.episode_at(*episode_ref("val_seen:1"))
    assert (split, n, ep) == ("val_seen", 1, ds.episodes("val_seen")[1])
    assert ds.episode_at(DEMO, -1)[:2] == ("val_seen", 0)  # no manifest: val_seen:0
    with pytest.raises(HettError, match=r"val_seen:3: the split has 3 episodes \(0..2\)"):
        ds.episode_at("val_seen", 3)
    with pytest.raises(HettError, match=f"--map {MAP_B} contradicts --episode val_seen:0, which is on {MAP_A}"):
        ds.episode_at("val_seen", 0, map_name=MAP_B)
    root = shutil.copytree(tiny_root, tmp_path / "root")
    (root / "synth.json").write_text(json.dumps({"demo_episode": "val_seen:2"}))
    assert CityNavDataset(root).episode_at(DEMO, -1)[:2] == ("val_seen", 2)


def test_one_maps_objects_are_read_without_checking_the_others(tiny_root, tmp_path):
    """`map_objects` (what a flight needs) gives the same objects as `objects`, checking only that map's
    records: a broken record of another map stops `objects` (naming it), not the flight's map."""
    import json
    import shutil

    from hett_uav.citynav.layout import DataRoot
    from hett_uav.errors import FormatError

    root = tmp_path / "root"
    shutil.copytree(tiny_root, root)
    ds = CityNavDataset(root)
    whole = CityNavDataset(root).objects
    assert len(whole) >= 2
    for name in whole:
        assert ds.map_objects(name) == whole[name]
    path = DataRoot(root).objects_path
    data = json.loads(path.read_text())
    first, other = sorted(data)[:2]
    data[other][next(iter(data[other]))]["position"] = "not a position"
    path.write_text(json.dumps(data))
    fresh = CityNavDataset(root)
    assert fresh.map_objects(first) == whole[first]
    with pytest.raises(FormatError, match=other):
        _ = fresh.objects


def test_a_map_without_an_entry_in_objects_json_is_refused_by_name(tiny_root, tmp_path):
    """`load_map_objects` (and the dataset's `map_objects`, before and after `objects`) tells a map
    objects.json has no entry for, refused naming the map, from a map whose entry holds no objects."""
    import shutil

    from hett_uav.citynav.formats import load_map_objects
    from hett_uav.errors import UnknownMapError

    root = DataRoot(shutil.copytree(tiny_root, tmp_path / "root"))
    data = json.loads(root.objects_path.read_text())
    data["emptyville_block_1"] = {}
    root.objects_path.write_text(json.dumps(data))
    assert load_map_objects(root.objects_path, MAP_B) == load_objects(root.objects_path)[MAP_B]
    assert load_map_objects(root.objects_path, "emptyville_block_1") == {}
    with pytest.raises(UnknownMapError, match="'nowhere_block_9' has no entry in .*objects.json"):
        load_map_objects(root.objects_path, "nowhere_block_9")
    ds = CityNavDataset(root)
    assert ds.map_objects("emptyville_block_1") == {}
    for _ in range(2):
        with pytest.raises(UnknownMapError, match="'nowhere_block_9' has no entry"):
            ds.map_objects("nowhere_block_9")
        assert ds.objects["emptyville_block_1"] == {}
