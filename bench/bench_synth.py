"""Generation time of the synthetic city, per map and per stage (plan, paint, save), on one core.

    python bench/bench_synth.py [--maps NAME ...] [--threads N] [--whole] [--humans]

Prints one row per map (size in pixels, objects, seconds per stage); with --whole, the wall time of
`generate` for the default city; with --humans, how its demonstrations score (CityNav's Human row:
NE 9.1-9.8 m, SR 87.9-89.3 %, OSR 95.3-96.4 %, SPL 57-63 %). cv2 runs --threads threads (default 1).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2

from hett_uav.citynav.layout import DataRoot
from hett_uav.citynav.mapinfo import real_map_table
from hett_uav.citynav.raster import MapRaster
from hett_uav.citynav.synth import build
from hett_uav.citynav.synth.paint import paint
from hett_uav.citynav.synth.plan import make_plan

DEFAULT_MAPS = ("cambridge_block_18", "birmingham_block_7", "cambridge_block_25", "birmingham_block_0",
                "cambridge_block_3", "cambridge_block_4", "cambridge_block_28", "birmingham_block_5")


def bench_map(name: str, out: Path, seed: int = 0) -> dict:
    b = real_map_table()[name]
    key = build._map_key(name)
    t0 = time.perf_counter()
    plan = make_plan(b, build._rng(seed, key, 1))
    t1 = time.perf_counter()
    rgb, h = paint(plan, build._rng(seed, key, 2))
    t2 = time.perf_counter()
    build._save_map(DataRoot(out), MapRaster(name, rgb, h + b.ground_level_m, b.x_min, b.y_max, 0.1, b.ground_level_m))
    t3 = time.perf_counter()
    return {"map": name, "px": f"{b.width_px}x{b.height_px}", "mpx": b.width_px * b.height_px / 1e6,
            "objects": len(plan.items), "plan_s": t1 - t0, "paint_s": t2 - t1, "save_s": t3 - t2, "total_s": t3 - t0}


def landmark_centroid_results(root: Path, refined: bool = True):
    """A rule that flies straight to the named landmark's centroid and stops: how far the landmark alone gets.

    Uses the official phrase-to-landmark matching (CityNavDataset.landmarks_for); the first matched landmark's
    polygon centroid is the final position. Episodes without a matched landmark fly nowhere (stay at start)."""
    from shapely.geometry import Polygon

    from hett_uav.citynav.dataset import CityNavDataset
    from hett_uav.citynav.layout import EVAL_SPLITS
    from hett_uav.citynav.metrics import EpisodeResult

    ds = CityNavDataset(root, refined=refined)
    out = []
    for split in EVAL_SPLITS:
        for e in ds.episodes(split):
            if e.dist_marker_to_target > 30.0:  # the released filter
                continue
            x0, y0, z0, _ = e.start_pose()
            lms = [o for o in ds.landmarks_for(e) if len(o.contour) >= 3]
            end = Polygon(lms[0].contour).centroid.coords[0] if lms else (x0, y0)
            out.append(EpisodeResult(e.episode_id, split, [(x0, y0, z0), (end[0], end[1], z0)], e.target_xyz,
                                     ds.difficulty_of(e)))
    return out


def print_splits(results) -> None:
    """One `citynav.metrics.summarise` table per split (rows: all and each difficulty), 3-D diagnostic added."""
    from hett_uav.citynav.metrics import by_split, diagnostic_3d, format_table

    for split, summary in by_split(results, diagnostic_3d).items():
        print(format_table({f"{split} {k}": m for k, m in summary.items()}, label="split subset"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="*", default=list(DEFAULT_MAPS))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--whole", action="store_true", help="also time generate() of the default city")
    ap.add_argument("--humans", action="store_true", help="score the default city's demonstrations (implies --whole)")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [bench_map(n, Path(tmp)) for n in args.maps]
        print(f"synthetic city generation, cv2 threads = {args.threads}")
        print(f"{'map':22s} {'pixels':>10s} {'objects':>8s} {'plan s':>7s} {'paint s':>8s} {'save s':>7s} "
              f"{'total s':>8s} {'s per 16 Mpx':>13s}")
        for r in rows:
            print(f"{r['map']:22s} {r['px']:>10s} {r['objects']:8d} {r['plan_s']:7.2f} {r['paint_s']:8.2f} "
                  f"{r['save_s']:7.2f} {r['total_s']:8.2f} {r['total_s'] / r['mpx'] * 16.0:13.2f}")
        if args.whole or args.humans:
            t0 = time.perf_counter()
            build.generate(Path(tmp) / "city", seed=0, progress=False)
            print(f"generate(default city): {time.perf_counter() - t0:.1f} s")
        if args.humans:
            from hett_uav.citynav.synth.check import demonstration_results

            for refined in (True, False):
                print(f"demonstrations ({'refined' if refined else 'original'} set, filtered as released):")
                print_splits(demonstration_results(Path(tmp) / "city", refined=refined))
            print("fly to the named landmark's centroid and stop (refined set):")
            print_splits(landmark_centroid_results(Path(tmp) / "city"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
