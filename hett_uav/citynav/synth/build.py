"""Generate a complete CityNav data root: rasters, objects, descriptions, episodes of every split, both sets.

Determinism: every random draw comes from a numpy Generator seeded by (seed, CRC32 of the map name,
purpose) or (seed, split, purpose); JSON is written with the dicts' insertion order, which is fixed.
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from hett_uav.citynav.formats import CityObject, Description, Episode, save_descriptions, save_episodes, save_objects
from hett_uav.citynav.layout import DIFFICULTIES, EVAL_SPLITS, SPLITS, DataRoot
from hett_uav.citynav.mapinfo import VAL_UNSEEN_MAPS, MapBounds, real_map_table, split_map_name, write_bounds_csv
from hett_uav.citynav.raster import MapRaster, save_map
from hett_uav.citynav.synth import humans
from hett_uav.citynav.synth.language import ERROR_KINDS, Phrases, describe, inject, table1_rates
from hett_uav.citynav.synth.paint import paint
from hett_uav.citynav.synth.plan import Item, Plan, make_plan
from hett_uav.errors import HettError
from hett_uav.io import write_json

GENERATOR = "hett-uav synth"
SYNTH_VERSION = "v2"  # v2: 3 + 3 unseen maps of 96 targets (>= 1,000 episodes per unseen split)
#: Default map choice: smaller real blocks first so that the default city is quick to build and to use.
SEEN_ORDER = ("cambridge_block_18", "birmingham_block_7", "cambridge_block_25", "birmingham_block_0",
              "cambridge_block_12", "birmingham_block_2", "cambridge_block_13", "birmingham_block_3")
TEST_ORDER = ("cambridge_block_4", "cambridge_block_28", "birmingham_block_9", "cambridge_block_20")
VAL_UNSEEN_ORDER = ("cambridge_block_3", "birmingham_block_5", "cambridge_block_2", "cambridge_block_10")
TARGET_KIND_P = {"Car": 0.5, "Building": 0.35, "Ground": 0.1, "Parking": 0.05}
LANDMARK_RANGE_M = (15.0, 80.0)
MAX_CAR_SHARE = 0.65


class SynthError(HettError):
    """A generator request that cannot be met (too many maps, bad counts)."""


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) for k in key]))


def _map_key(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


def select_maps(n_seen: int, n_val_unseen: int, n_test_unseen: int) -> dict[str, str]:
    """Real map names -> role ('seen', 'val_unseen', 'test_unseen'); seen and unseen never share a map."""
    for label, n in (("n_seen_maps", n_seen), ("n_val_unseen_maps", n_val_unseen),
                     ("n_test_unseen_maps", n_test_unseen)):
        if n < 0:
            raise SynthError(f"{label} must be >= 0, got {n}")
    if n_seen < 1:
        raise SynthError("n_seen_maps must be at least 1 (train_seen needs a map)")
    table = real_map_table()
    if n_val_unseen > len(VAL_UNSEEN_MAPS):
        raise SynthError(f"n_val_unseen_maps is {n_val_unseen}, but CityNav has only {len(VAL_UNSEEN_MAPS)} "
                         f"val-unseen maps ({', '.join(VAL_UNSEEN_MAPS)})")
    rest = [n for n in table if n not in VAL_UNSEEN_MAPS]
    if n_seen + n_test_unseen > len(rest):
        raise SynthError(f"n_seen_maps + n_test_unseen_maps is {n_seen + n_test_unseen}, more than the {len(rest)} "
                         "real maps outside the val-unseen set")
    by_area = sorted(rest, key=lambda n: (min(table[n].width_px, table[n].height_px) < 1000,
                                          table[n].width_px * table[n].height_px, n))
    test = [n for n in TEST_ORDER][:n_test_unseen]
    seen = [n for n in SEEN_ORDER if n not in test][:n_seen]
    for n in by_area:
        if len(test) < n_test_unseen and n not in seen and n not in test and len(test) * 4 <= len(seen) + len(test):
            test.append(n)
        elif len(seen) < n_seen and n not in seen and n not in test:
            seen.append(n)
        elif len(test) < n_test_unseen and n not in seen and n not in test:
            test.append(n)
    roles = {n: "seen" for n in seen}
    roles.update({n: "val_unseen" for n in VAL_UNSEEN_ORDER[:n_val_unseen]})
    roles.update({n: "test_unseen" for n in test})
    return roles


# -- per map --------------------------------------------------------------------------------------------

def _annotate_lots(plan: Plan) -> None:
    """Number aisles and cars as a person reading the lot from above would: rows from the north (or west)."""
    for lot in plan.lots:
        d = lot["along_dir"]
        rows_ew = abs(d[0]) >= abs(d[1])
        aisles = [a for a in lot["aisles"] if a]
        if rows_ew:
            aisles.sort(key=lambda a: -np.mean([c.centre[1] for c in a]))
            key, aisle_from, car_from = (lambda c: c.centre[0]), "north", "west"
        else:
            aisles.sort(key=lambda a: np.mean([c.centre[0] for c in a]))
            key, aisle_from, car_from = (lambda c: -c.centre[1]), "west", "north"
        lm_names = [n for n in (lot["name"], lot["owner"]) if n]
        for ia, cars in enumerate(aisles, 1):
            cars.sort(key=key)
            for ic, car in enumerate(cars, 1):
                left = cars[ic - 2] if ic >= 2 else (cars[ic] if ic < len(cars) else car)
                right = cars[ic] if ic < len(cars) else left
                car.attrs.update(aisle=ia, aisle_pos=ic, aisle_from=aisle_from, car_from=car_from,
                                 n_aisles=len(aisles), aisle_len=len(cars),
                                 left_colour=left.attrs["colour"], right_colour=right.attrs["colour"],
                                 lot_landmarks=lm_names)


def _street_neighbours(plan: Plan) -> None:
    street = [it for it in plan.items if it.kind == "Car" and it.attrs.get("place") == "street"]
    if not street:
        return
    xy = np.array([c.centre for c in street])
    for k, car in enumerate(street):
        d = np.linalg.norm(xy - xy[k], axis=1)
        d[k] = np.inf
        j = int(np.argmin(d))
        car.attrs.update(left_colour=street[j].attrs["colour"], right_colour=street[j].attrs["colour"])


def _pick_targets(plan: Plan, rng, n: int) -> list[tuple[Item, Item]]:
    """(target, landmark) pairs: non-landmark objects with a landmark whose centroid is 15-80 m away.

    A car in a lot may take the lot (or the shop it belongs to) as its landmark from 12 m on. Each object
    type gets its share of TARGET_KIND_P; a share a map cannot fill passes to the others, but cars never
    take more than MAX_CAR_SHARE (so a map short of buildings yields fewer targets, not only cars).
    """
    landmarks = [it for it in plan.items if it.name]
    if not landmarks:
        return []
    lm_xy = np.array([it.centre for it in landmarks])
    pools: dict[str, list[tuple[Item, Item]]] = {k: [] for k in TARGET_KIND_P}
    lo, hi = LANDMARK_RANGE_M
    for it in plan.items:
        if it.name or not plan.inside_map(it.centre, 8.0):
            continue
        if it.kind == "Building" and it.attrs.get("footprint_m2", 0) < 25:
            continue
        d = np.linalg.norm(lm_xy - np.array(it.centre), axis=1)
        lot_names = it.attrs.get("lot_landmarks", []) if it.kind == "Car" else []
        cands = [k for k, lm in enumerate(landmarks) if lm.name in lot_names and 12.0 <= d[k] <= hi]
        if cands and rng.random() < 0.75:
            pools["Car"].append((it, landmarks[cands[int(rng.integers(len(cands)))]]))
            continue
        ok = np.nonzero((d >= lo) & (d <= hi))[0]
        if not len(ok):
            continue
        w = 1.0 / (d[ok] + 10.0)
        pools[it.kind].append((it, landmarks[int(ok[int(rng.choice(len(ok), p=w / w.sum()))])]))
    for k in pools:
        pools[k] = [pools[k][int(i)] for i in rng.permutation(len(pools[k]))]
    quota = {k: int(round(p * n)) for k, p in TARGET_KIND_P.items()}
    quota["Car"] = n - sum(v for k, v in quota.items() if k != "Car")
    out: list[tuple[Item, Item]] = []
    for k in TARGET_KIND_P:
        out.extend(pools[k][:quota[k]])
        pools[k] = pools[k][quota[k]:]
    car_cap = int(MAX_CAR_SHARE * n)
    for k in ("Building", "Ground", "Parking", "Car"):
        room = n - len(out)
        if k == "Car":
            room = min(room, car_cap - sum(1 for t, _ in out if t.kind == "Car"))
        out.extend(pools[k][:max(room, 0)])
    index = {id(it): k for k, it in enumerate(plan.items)}
    out.sort(key=lambda tl: index[id(tl[0])])
    return out


def _item_json(plan: Plan, it: Item, oid: int, ground: float) -> CityObject:
    poly = it.poly
    cx, cy = it.centre
    if it.kind == "Building":
        dims = [round(it.attrs["length_m"], 2), round(it.attrs["width_m"], 2), round(it.height_m, 2)]
    elif it.kind == "Car":
        dims = [round(it.attrs["length_m"], 2), round(float(np.linalg.norm(poly[3] - poly[0])), 2),
                round(it.height_m, 2)]
    else:
        e1, e2 = np.linalg.norm(poly[1] - poly[0]), np.linalg.norm(poly[-1] - poly[0])
        dims = [round(float(max(e1, e2)), 2), round(float(min(e1, e2)), 2), 0.0]
    return CityObject(map_name=plan.bounds.name, id=oid, name=it.name, object_type=it.kind,
                      position=[round(cx, 3), round(cy, 3), round(ground + it.height_m, 3)], dimension=dims,
                      descriptions=[], contour=[[round(float(p[0]), 3), round(float(p[1]), 3)] for p in poly])


def _surface_z(height_abs: np.ndarray, b: MapBounds, xy) -> float:
    col = int((xy[0] - b.x_min) / 0.1)
    row = int((b.y_max - xy[1]) / 0.1)
    row, col = min(max(row, 0), height_abs.shape[0] - 1), min(max(col, 0), height_abs.shape[1] - 1)
    v = float(height_abs[row, col])
    return b.ground_level_m if math.isnan(v) else v


def build_map(root: DataRoot, name: str, role: str, seed: int, targets_per_map: int, descriptions_per_target: int,
              val_seen_fraction: float):
    """Plan, paint and save one map; returns (objects, referrals, episodes-by-split, plan).

    `targets_per_map` is the number of targets this map is asked for (`map_targets` of its role)."""
    b = real_map_table()[name]
    key = _map_key(name)
    plan = make_plan(b, _rng(seed, key, 1))
    rgb, h_rel = paint(plan, _rng(seed, key, 2))
    height_abs = (h_rel + np.float32(b.ground_level_m)).astype(np.float32)
    save_map(root, MapRaster(name, rgb, height_abs, b.x_min, b.y_max, 0.1, b.ground_level_m))
    _annotate_lots(plan)
    _street_neighbours(plan)
    rng = _rng(seed, key, 3)
    ids = {id(it): k for k, it in enumerate(plan.items)}
    objects = {ids[id(it)]: _item_json(plan, it, ids[id(it)], b.ground_level_m) for it in plan.items}
    pairs = _pick_targets(plan, rng, targets_per_map)
    area, block = split_map_name(name)
    refs, episodes = {}, []
    n_val = 0 if role != "seen" else max(1 if len(pairs) >= 5 else 0, int(round(val_seen_fraction * len(pairs))))
    val_idx = set(int(i) for i in rng.choice(len(pairs), size=n_val, replace=False)) if n_val else set()
    for t_index, (target, lm) in enumerate(pairs):
        oid = ids[id(target)]
        split = ("val_seen" if t_index in val_idx else "train_seen") if role == "seen" else role
        offset = int(rng.integers(4))
        refs[oid] = []
        for k in range(descriptions_per_target):
            ref = describe(plan, target, lm, offset + k, rng)
            refs[oid].append((ref, lm))
            f = humans.human_flight(rng, b, target.centre, lm.centre, b.ground_level_m)
            marker_xyz = [[round(m[0], 3), round(m[1], 3), round(_surface_z(height_abs, b, m), 3)] for m in f.markers]
            tpos = list(objects[oid].position)
            episodes.append(Episode(
                area=area, block=int(block), object_ids=[oid], ann_ids=[k], descriptions=[ref.text],
                trajectory=f.trajectory, marker_positions=marker_xyz, target_positions=[tpos for _ in marker_xyz],
                total_score=round(100.0 * math.exp(-f.dist_marker_to_target_m / 20.0), 2),
                dist_marker_to_target=round(f.dist_marker_to_target_m, 3), split=split,
                dist_start_to_target=round(f.dist_start_to_target_m, 3)))
    landmark_names = sorted({it.name for it in plan.items if it.name})
    return objects, refs, episodes, landmark_names, plan


# -- the whole root -------------------------------------------------------------------------------------

def _difficulty_thresholds(eps: list[Episode]) -> tuple[float, float]:
    d = np.sort([e.dist_start_to_target for e in eps])
    if len(d) == 0:
        return (0.0, 0.0)
    return (float(np.round(np.quantile(d, 1 / 3), 3)), float(np.round(np.quantile(d, 2 / 3), 3)))


def _difficulty(e: Episode, th: tuple[float, float]) -> str:
    if e.dist_start_to_target < th[0]:
        return "easy"
    return "medium" if e.dist_start_to_target < th[1] else "hard"


def map_targets(role: str, targets_per_map: int, unseen_target_factor: int) -> int:
    """Targets asked of one map: `targets_per_map` on a seen map, `unseen_target_factor` times that on an
    unseen one (the unseen splits are only scored, so they are made large enough for SR to tell)."""
    return targets_per_map if role == "seen" else targets_per_map * unseen_target_factor


def generate(out_dir, *, seed: int = 0, progress: bool = True, n_seen_maps: int = 4, n_val_unseen_maps: int = 3,
             n_test_unseen_maps: int = 3, targets_per_map: int = 48, unseen_target_factor: int = 2,
             descriptions_per_target: int = 4, val_seen_fraction: float = 0.12,
             error_rates: dict[str, dict[str, float]] | None = None) -> None:
    """Write a complete CityNav data root (both annotation sets, rasters, objects, manifest) into out_dir.

    The defaults give >= 1,000 refined episodes in each unseen split (SR standard error <= 1.6 points)
    while train_seen / val_seen are the ones of the 4-seen-map city the shipped checkpoint was trained on
    (a seen map's draws depend only on the seed, its name and `targets_per_map`)."""
    if targets_per_map < 1 or descriptions_per_target < 1 or unseen_target_factor < 1:
        raise SynthError(f"targets_per_map, unseen_target_factor and descriptions_per_target must be >= 1, got "
                         f"{targets_per_map}, {unseen_target_factor}, {descriptions_per_target}")
    if not 0.0 <= val_seen_fraction < 1.0:
        raise SynthError(f"val_seen_fraction must be in [0, 1), got {val_seen_fraction}")
    rates = table1_rates() if error_rates is None else error_rates
    for split in SPLITS:
        if sum(rates.get(split, {}).get(k, 0.0) for k in ERROR_KINDS) > 1.0:
            raise SynthError(f"error rates of split {split} add up to more than 1")
    roles = select_maps(n_seen_maps, n_val_unseen_maps, n_test_unseen_maps)
    root = DataRoot(out_dir)
    root.path.mkdir(parents=True, exist_ok=True)
    names = list(roles)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(names), desc="synthetic city", unit="map")
    objects_all, refs_all, eps_all, lm_names = {}, {}, [], {}
    for name in names:
        if bar is not None:
            bar.set_postfix_str(name)
        objs, refs, eps, lms, _ = build_map(root, name, roles[name], seed,
                                            map_targets(roles[name], targets_per_map, unseen_target_factor),
                                            descriptions_per_target, val_seen_fraction)
        objects_all[name], refs_all[name], lm_names[name] = objs, refs, lms
        eps_all.extend(eps)
        if bar is not None:
            bar.update(1)
    write_bounds_csv(root.bounds_path, {n: real_map_table()[n] for n in names})

    if bar is not None:
        bar.set_postfix_str("descriptions and episodes")
    # errors per split, disjoint kinds, exact counts round(rate * n)
    kind_of: dict[tuple[str, int, int], str] = {}
    for s_index, split in enumerate(SPLITS):
        eps = [e for e in eps_all if e.split == split]
        rng = _rng(seed, 1000 + s_index, 7)
        perm = [eps[int(i)] for i in rng.permutation(len(eps))]
        pos = 0
        for kind in ERROR_KINDS:
            n = int(round(rates.get(split, {}).get(kind, 0.0) * len(eps)))
            for e in perm[pos:pos + n]:
                kind_of[e.episode_id] = kind
            pos += n
    # texts and phrases of both sets
    noisy_desc: dict[str, dict[int, list[Description]]] = {}
    clean_desc: dict[str, dict[int, list[Description]]] = {}
    noisy_text: dict[tuple[str, int, int], str] = {}
    errors = []
    for name in names:
        rng = _rng(seed, _map_key(name), 8)
        noisy_desc[name], clean_desc[name] = {}, {}
        for oid, lst in refs_all[name].items():
            texts = []
            noisy_desc[name][oid], clean_desc[name][oid] = [], []
            for k, (ref, _lm) in enumerate(lst):
                kind = kind_of.get((name, oid, k))
                clean = Phrases(ref.phrases.target, list(ref.phrases.landmarks), list(ref.phrases.surroundings))
                if kind is None:
                    text, ph = ref.text, clean
                else:
                    text, ph = inject(kind, ref, lm_names[name], rng)
                if kind == "deletion":
                    clean = Phrases(ph.target, [], list(ph.surroundings))
                noisy_text[(name, oid, k)] = text
                texts.append(text if kind == "deletion" else ref.text)
                noisy_desc[name][oid].append(Description(ph.target, ph.landmarks, ph.surroundings))
                clean_desc[name][oid].append(Description(clean.target, clean.landmarks, clean.surroundings))
            objects_all[name][oid].descriptions = texts
    for e in eps_all:
        kind = kind_of.get(e.episode_id)
        if kind:
            errors.append({"split": e.split, "map": e.map_name, "object_id": e.object_id,
                           "ann_id": e.description_index, "kind": kind})
    save_objects(root.objects_path, objects_all)
    save_descriptions(root.descriptions_path, noisy_desc)
    save_descriptions(root.path / "processed_citynav" / "processed_descriptions.json", clean_desc)
    thresholds = {}
    for split in SPLITS:
        original = [_with_text(e, noisy_text[e.episode_id]) for e in eps_all if e.split == split]
        refined = [e for e in eps_all if e.split == split and kind_of.get(e.episode_id) != "deletion"]
        save_episodes(root.episodes_path(split), original)
        save_episodes(root.episodes_path(split, refined=True), refined)
        if split in EVAL_SPLITS:
            th = _difficulty_thresholds(original)
            thresholds[split] = {"easy_below_m": th[0], "hard_from_m": th[1]}
            for diff in DIFFICULTIES:
                save_episodes(root.episodes_path(split, diff), [e for e in original if _difficulty(e, th) == diff])
                save_episodes(root.episodes_path(split, diff, refined=True),
                              [e for e in refined if _difficulty(e, th) == diff])
    write_json(root.path / "synth_errors.json", errors)
    seen = [n for n in names if roles[n] == "seen"]
    write_json(root.manifest_path, {
        "generator": GENERATOR, "version": SYNTH_VERSION, "seed": seed, "default_map": seen[0],
        "maps": {n: ("train_seen+val_seen" if roles[n] == "seen" else roles[n]) for n in names},
        "params": {"n_seen_maps": n_seen_maps, "n_val_unseen_maps": n_val_unseen_maps,
                   "n_test_unseen_maps": n_test_unseen_maps, "targets_per_map": targets_per_map,
                   "unseen_target_factor": unseen_target_factor, "descriptions_per_target": descriptions_per_target,
                   "val_seen_fraction": val_seen_fraction},
        "difficulty": {"by": "dist_start_to_target tertiles of the original split", **thresholds},
        "error_rates": {s: {k: rates.get(s, {}).get(k, 0.0) for k in ERROR_KINDS} for s in SPLITS},
        "counts": {s: sum(1 for e in eps_all if e.split == s) for s in SPLITS},
    }, indent=1)
    if bar is not None:
        bar.close()


def _with_text(e: Episode, text: str) -> Episode:
    return Episode(area=e.area, block=e.block, object_ids=list(e.object_ids), ann_ids=list(e.ann_ids),
                   descriptions=[text], trajectory=e.trajectory, marker_positions=e.marker_positions,
                   target_positions=e.target_positions, total_score=e.total_score,
                   dist_marker_to_target=e.dist_marker_to_target, split=e.split,
                   dist_start_to_target=e.dist_start_to_target)
