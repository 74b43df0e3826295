"""How the generated demonstrations score: the Human row of CityNav's tables, measured on a data root.

The human's positions are the episode's reference path (start, 5 m strides along the trajectory, final
marker) at the fixed altitude; its final position is the final marker. Episodes the released filter
drops (marker > 30 m from the target, > 500 teacher actions) are left out, as in the benchmark.
"""

from __future__ import annotations

from pathlib import Path

from hett_uav.citynav.layout import DIFFICULTIES, EVAL_SPLITS, SPLITS, DataRoot


def demonstration_results(root: str | Path, refined: bool = True, splits=SPLITS):
    """EpisodeResult per kept episode of each split (difficulty filled in for the evaluation splits)."""
    from hett_uav.citynav.episodes import filter_reason, reference_path
    from hett_uav.citynav.formats import load_episodes
    from hett_uav.citynav.metrics import EpisodeResult
    from hett_uav.citynav.raster import map_bounds_for

    root = DataRoot(root)
    results = []
    for split in splits:
        difficulty = {}
        if split in EVAL_SPLITS:
            for d in DIFFICULTIES:
                for e in load_episodes(root.episodes_path(split, d, refined=refined)):
                    difficulty[e.episode_id] = d
        for e in load_episodes(root.episodes_path(split, refined=refined)):
            ground = map_bounds_for(root, e.map_name).ground_level_m
            if filter_reason(e, ground) is not None:
                continue
            path = reference_path(e, ground_level_m=ground)
            fx, fy, _ = e.final_marker_xyz
            if (path[-1][0], path[-1][1]) != (fx, fy):
                path.append((fx, fy, path[-1][2]))
            results.append(EpisodeResult(e.episode_id, split, path, e.target_xyz, difficulty.get(e.episode_id)))
    return results
