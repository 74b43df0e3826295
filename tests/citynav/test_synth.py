"""The synthetic city: determinism, splits, files that load, landmarks in the text, error rates, rasters, views."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from hett_uav.citynav.formats import load_descriptions, load_episodes, load_objects
from hett_uav.citynav.layout import DIFFICULTIES, EVAL_SPLITS, SPLITS, DataRoot
from hett_uav.citynav.mapinfo import VAL_UNSEEN_MAPS, read_bounds_csv, real_map_table
from hett_uav.citynav.raster import load_map
from hett_uav.citynav.render import Renderer
from hett_uav.citynav.synth import SynthError, generate, select_maps
from hett_uav.citynav.synth.language import nearest_landmark, table1_rates, typo

TINY = dict(n_seen_maps=2, n_val_unseen_maps=1, n_test_unseen_maps=1, targets_per_map=10, descriptions_per_target=3)
#: no val-unseen map (those are all full 400 m blocks): three small maps, high error rates to see every kind
SMALL = dict(n_seen_maps=2, n_val_unseen_maps=0, n_test_unseen_maps=1, targets_per_map=8, descriptions_per_target=2,
             error_rates={s: {"missing": 0.1, "minor": 0.2, "major": 0.1, "deletion": 0.1} for s in SPLITS})


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "city"
    generate(out, seed=0, progress=False, **TINY)
    return out


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth_small") / "city"
    generate(out, seed=0, progress=False, **SMALL)
    return out


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _episodes(root: Path, split: str, refined: bool, difficulty=None):
    return load_episodes(DataRoot(root).episodes_path(split, difficulty, refined=refined))


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_differs(small, tmp_path, monkeypatch):
    import tqdm

    bars = []

    class Recorder(tqdm.tqdm):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            bars.append(self)

    monkeypatch.setattr(tqdm, "tqdm", Recorder)
    again = tmp_path / "again"
    generate(again, seed=0, progress=True, **SMALL)  # the bar does not change a byte
    assert _digests(again) == _digests(small)
    n_maps = SMALL["n_seen_maps"] + SMALL["n_val_unseen_maps"] + SMALL["n_test_unseen_maps"]
    assert [(b.total, b.n, b.unit) for b in bars] == [(n_maps, n_maps, "map")]  # counts maps, not maps + 1
    other = tmp_path / "other"
    generate(other, seed=1, progress=False, **SMALL)
    a, b = _digests(small), _digests(other)
    assert a.keys() == b.keys()
    for name in ("cityrefer/objects.json", "citynav/citynav_train_seen.json"):
        assert a[name] != b[name]
    assert any(a[k] != b[k] for k in a if k.endswith(".png"))


def test_seen_and_unseen_maps_are_disjoint(city):
    manifest = json.loads((city / "synth.json").read_text())
    maps = {s: {e.map_name for e in _episodes(city, s, False)} for s in SPLITS}
    seen = maps["train_seen"] | maps["val_seen"]
    unseen = maps["val_unseen"] | maps["test_unseen"]
    assert seen and maps["val_unseen"] and maps["test_unseen"]
    assert not seen & unseen
    assert not maps["val_unseen"] & maps["test_unseen"]
    assert maps["val_unseen"] <= set(VAL_UNSEEN_MAPS)
    assert maps["val_seen"] <= maps["train_seen"]
    assert manifest["default_map"] in maps["train_seen"]
    assert set(manifest["maps"]) == set(DataRoot(city).map_names())
    train_targets = {(e.map_name, e.object_id) for e in _episodes(city, "train_seen", True)}
    val_targets = {(e.map_name, e.object_id) for e in _episodes(city, "val_seen", True)}
    assert not train_targets & val_targets


def test_select_maps_scales_and_refuses_too_many():
    roles = select_maps(20, 4, 6)
    assert sum(r == "seen" for r in roles.values()) == 20 and len(roles) == 30
    assert {n for n, r in roles.items() if r == "val_unseen"} == set(VAL_UNSEEN_MAPS)
    with pytest.raises(SynthError, match="val-unseen"):
        select_maps(2, 5, 1)
    with pytest.raises(SynthError, match="more than"):
        select_maps(30, 1, 10)


@pytest.mark.parametrize("refined", [False, True])
def test_every_split_and_difficulty_file_loads_and_partitions(city, refined):
    for split in SPLITS:
        eps = _episodes(city, split, refined)
        assert eps, split
        assert all(e.split == split and len(e.trajectory[0]) == 5 for e in eps)
        if split not in EVAL_SPLITS:
            continue
        parts = [[e.episode_id for e in _episodes(city, split, refined, d)] for d in DIFFICULTIES]
        ids = [i for p in parts for i in p]
        assert len(ids) == len(set(ids))
        assert sorted(ids) == sorted(e.episode_id for e in eps)
        assert all(parts), f"{split}: an empty difficulty"


def test_targets_exist_and_refined_instructions_name_their_landmark(city):
    root = DataRoot(city)
    objects = load_objects(root.objects_path)
    clean = load_descriptions(city / "processed_citynav" / "processed_descriptions.json")
    kinds = set()
    for split in SPLITS:
        for e in _episodes(city, split, True):
            obj = objects[e.map_name][e.object_id]
            kinds.add(obj.object_type)
            assert not obj.name, "targets are not themselves landmarks"
            assert e.target_positions[-1] == obj.position
            assert obj.descriptions[e.description_index] == e.instruction
            phrases = clean[e.map_name][e.object_id][e.description_index]
            assert len(phrases.landmarks) == 1
            lm = phrases.landmarks[0]
            assert lm in e.instruction
            names = {o.name: o for o in objects[e.map_name].values() if o.name}
            assert lm in names
            d = np.hypot(*(np.array(names[lm].position[:2]) - np.array(obj.position[:2])))
            assert d <= 80.0 + 1e-6
            start = e.start_pose()
            assert start[2] == pytest.approx(real_map_table()[e.map_name].ground_level_m + 50.0, abs=1e-3)
    assert {"Car", "Building"} <= kinds
    for objs in objects.values():
        types = {o.object_type for o in objs.values()}
        assert types == {"Building", "Car", "Ground", "Parking"}


def test_original_error_rates_follow_table1(city):
    errors = json.loads((city / "synth_errors.json").read_text())
    rates = table1_rates()
    for split in SPLITS:
        n = len(_episodes(city, split, False))
        for kind, rate in rates[split].items():
            count = sum(1 for e in errors if e["split"] == split and e["kind"] == kind)
            assert abs(count / n - rate) <= 0.5 / n + 1e-9, (split, kind, count, n)
        deletions = sum(1 for e in errors if e["split"] == split and e["kind"] == "deletion")
        assert len(_episodes(city, split, True)) == n - deletions


def test_each_error_kind_is_what_it_says(small):
    root = DataRoot(small)
    objects = load_objects(root.objects_path)
    noisy = load_descriptions(root.descriptions_path)
    clean = load_descriptions(small / "processed_citynav" / "processed_descriptions.json")
    errors = json.loads((small / "synth_errors.json").read_text())
    by_id = {(e["map"], e["object_id"], e["ann_id"]): e["kind"] for e in errors}
    assert {e["kind"] for e in errors} == {"missing", "minor", "major", "deletion"}
    original = {e.episode_id: e for s in SPLITS for e in _episodes(small, s, False)}
    refined = {e.episode_id: e for s in SPLITS for e in _episodes(small, s, True)}
    for eid, ep in original.items():
        m, oid, k = eid
        names = sorted(o.name for o in objects[m].values() if o.name)
        kind = by_id.get(eid)
        nz, cl = noisy[m][oid][k], clean[m][oid][k]
        if kind is None:
            assert nz == cl and ep.instruction == refined[eid].instruction
        elif kind == "deletion":
            assert eid not in refined
            assert not any(n in ep.instruction for n in names)
        else:
            true_lm = cl.landmarks[0]
            assert true_lm in refined[eid].instruction
            if kind == "missing":
                assert nz.landmarks == []
            elif kind == "major":
                assert nz.landmarks and nz.landmarks[0] in names and nz.landmarks[0] != true_lm
            elif kind == "minor":
                changed_phrase = nz.landmarks != cl.landmarks
                changed_text = ep.instruction != refined[eid].instruction
                assert changed_phrase or changed_text
                if changed_phrase:
                    assert nearest_landmark(nz.landmarks[0], names) == true_lm


def test_typo_changes_a_word():
    rng = np.random.default_rng(3)
    for word in ("Merton", "Tesco", "aisle", "parking"):
        assert typo(word, rng) != word


def test_rasters_have_real_sizes_and_buildings_stand_above_the_ground(city):
    root = DataRoot(city)
    objects = load_objects(root.objects_path)
    table = real_map_table()
    assert set(read_bounds_csv(root.bounds_path)) == set(root.map_names())
    for name in root.map_names():
        r = load_map(root, name)
        b = table[name]
        assert r.shape == (b.height_px, b.width_px)
        assert (r.x_min, r.y_max) == pytest.approx((b.x_min, b.y_max))
        ground = float(np.nanpercentile(r.height_m, 5))
        assert ground == pytest.approx(b.ground_level_m, abs=0.05)
        tall = []
        for o in objects[name].values():
            if o.object_type == "Building":
                p = Polygon(o.contour).representative_point()
                tall.append(r.height_at(p.x, p.y) - b.ground_level_m)
        assert tall and np.median(tall) > 5.0
        assert all(8.0 <= o.position[2] - b.ground_level_m <= 40.0 for o in objects[name].values()
                   if o.object_type == "Building" and o.name)


def test_a_view_over_a_parking_lot_shows_cars(city):
    root = DataRoot(city)
    objects = load_objects(root.objects_path)
    name = json.loads((city / "synth.json").read_text())["default_map"]
    lots = [o for o in objects[name].values() if o.object_type == "Parking"]
    lot = max(lots, key=lambda o: Polygon(o.contour).area)
    cars = [o for o in objects[name].values() if o.object_type == "Car"
            and Polygon(lot.contour).contains(Polygon(o.contour).centroid)]
    assert len(cars) >= 10
    r = load_map(root, name)
    z = r.ground_level_m + 25.0
    obs = Renderer(r).render(lot.position[0], lot.position[1], z, 0.3)
    above = z - obs.depth_m - r.ground_level_m
    car_px = (above > 1.0) & (above < 2.3)
    assert car_px.mean() > 0.05
    rgb = obs.rgb.reshape(-1, 3).astype(int)
    assert rgb.std(axis=0).mean() > 20


def test_default_city_has_1000_episodes_per_unseen_split():
    """The built-in city's unseen splits are large enough for SR to tell (SE <= 1.6 points): counted
    from the plans the generator's defaults make, without painting."""
    import inspect

    from hett_uav.citynav.synth.build import _annotate_lots, _map_key, _pick_targets, _rng, map_targets
    from hett_uav.citynav.synth.plan import make_plan

    d = {k: p.default for k, p in inspect.signature(generate).parameters.items()}
    roles = select_maps(d["n_seen_maps"], d["n_val_unseen_maps"], d["n_test_unseen_maps"])
    counts = {"val_unseen": 0, "test_unseen": 0}
    for name, role in roles.items():
        if role == "seen":
            continue
        plan = make_plan(real_map_table()[name], _rng(d["seed"], _map_key(name), 1))
        _annotate_lots(plan)
        n = map_targets(role, d["targets_per_map"], d["unseen_target_factor"])
        counts[role] += len(_pick_targets(plan, _rng(d["seed"], _map_key(name), 3), n)) * d["descriptions_per_target"]
    assert counts["val_unseen"] >= 1000 and counts["test_unseen"] >= 1000, counts
    assert sum(r == "seen" for r in roles.values()) == 4


@pytest.mark.slow
def test_unseen_target_factor_leaves_seen_splits_byte_identical(small, tmp_path):
    """Enlarging the unseen splits does not touch train_seen / val_seen (the shipped checkpoint's data)."""
    one = tmp_path / "one"
    generate(one, seed=0, progress=False, **{**SMALL, "unseen_target_factor": 1})
    a, b = _digests(small), _digests(one)
    for split in ("train_seen", "val_seen"):
        for sub in ("citynav", "processed_citynav"):
            assert a[f"{sub}/citynav_{split}.json"] == b[f"{sub}/citynav_{split}.json"]
    assert len(_episodes(small, "test_unseen", False)) > len(_episodes(one, "test_unseen", False))
