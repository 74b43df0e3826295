"""The built-in synthetic city: a complete CityNav data root generated from a seed.

`generate(out_dir, seed=0, ...)` writes, in the official layout (`../shared/citynav-format.md`):

* `rgbd/{map}.png` / `.tif` for real CityNav map names, at their real bounds, raster sizes (0.1 m) and
  ground levels (`mapinfo.real_map_table()`); heights are absolute (ground level + object height).
  Default: 4 seen maps (smaller real blocks, for 2 CPU cores) with 48 targets each, 3 val-unseen maps (of
  `mapinfo.VAL_UNSEEN_MAPS`) and 3 test-unseen maps with 96 targets each (`unseen_target_factor` 2), so
  that each unseen split has >= 1,000 episodes; `select_maps` scales to all 40. Also `rgbd/bounds.csv`.
* `cityrefer/objects.json`: every building, car, ground and parking lot, with position (centre, z = top),
  dimension (length, width, height), footprint contour; landmarks carry OpenStreetMap-like names.
* One episode per (target, description index): a human-like demonstration (`humans.human_flight`) whose
  start is 100-350 m from the target at ground + 50 m; poses are 5 floats (x, y, z, yaw, pitch).
  `marker_positions[-1]` is the final marker on the surface below it (z = surface height);
  `target_positions` repeats the target's position once per marker; `dist_marker_to_target` is the 2-D
  distance; `total_score` = 100 exp(-dist_marker_to_target / 20 m).
* Splits: targets of seen maps go to `train_seen` or `val_seen` (about 12 % of the targets; a target is
  never in both); every target of an unseen map is in its map's split. Difficulty files of the three
  evaluation splits cut `dist_start_to_target` at the split's tertiles (easy < t1 <= medium < t2 <= hard,
  thresholds in `synth.json`), the same thresholds for both annotation sets.
* Two annotation sets. Refined: `processed_citynav/` episodes (clean text; the deletion-kind episodes left
  out) and, our addition, `processed_citynav/processed_descriptions.json` (clean phrases).
  Original: `citynav/` episodes and `cityrefer/processed_descriptions.json`, with HETT's Table 1 error
  kinds injected at Table 1's per-split rates (count / original split size), disjoint, exactly
  round(rate * n) per split: missing (no landmark phrase extracted), minor (a typo in the landmark phrase,
  still nearest to the right landmark by Levenshtein distance, and/or in the instruction text), major
  (another landmark of the same map extracted), deletion (the instruction names no landmark, only a
  generic "the shop"; original set only). objects.json `descriptions` hold the refined text, and for
  deletion-kind descriptions the landmark-free text (it has no refined version).
* `synth_errors.json` (our addition): every injected error {split, map, object_id, ann_id, kind};
  `synth.json`: generator, version, seed, default map, map -> split, parameters, thresholds, rates.

Same seed, same bytes: every draw comes from numpy Generators seeded by (seed, CRC32(map name), purpose).
"""

from hett_uav.citynav.synth.build import SynthError, generate, select_maps

__all__ = ["SynthError", "generate", "select_maps"]
