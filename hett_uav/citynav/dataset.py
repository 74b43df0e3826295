"""A CityNav data root as one object: episodes per split and difficulty, objects, descriptions, rasters.

Everything loads on first use and stays cached; map rasters (a full map is 4001 x 4001, about 110 MB with
its height raster) are kept in a small least-recently-used cache. Landmarks of an episode are found as the
released code finds them: each extracted landmark phrase goes to the map's landmark with the smallest
Levenshtein distance, keeping the largest polygon among landmarks that share a name, with no threshold.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path

from rapidfuzz.distance import Levenshtein

from hett_uav.citynav.formats import (
    CityObject,
    Description,
    Episode,
    load_descriptions,
    load_episodes,
    map_objects_from_json,
    no_entry_error,
    objects_from_json,
    read_json_file,
)
from hett_uav.citynav.layout import DEMO, DIFFICULTIES, SPLITS, DataRoot, episode_ref
from hett_uav.citynav.navmap import NavFrame
from hett_uav.citynav.raster import MapRaster, load_map, map_bounds_for
from hett_uav.errors import DataRootError, FormatError, HettError

REFINED_DESCRIPTIONS = Path("processed_citynav") / "processed_descriptions.json"


def polygon_area_m2(contour: list[list[float]]) -> float:
    """Shoelace area of an open ring of (x, y) points."""
    n = len(contour)
    if n < 3:
        return 0.0
    s = 0.0
    for i in range(n):
        x0, y0 = contour[i][0], contour[i][1]
        x1, y1 = contour[(i + 1) % n][0], contour[(i + 1) % n][1]
        s += x0 * y1 - x1 * y0
    return abs(s) * 0.5


class CityNavDataset:
    """One data root; `refined=True` reads `processed_citynav/` (HETT's refined annotations)."""

    def __init__(self, root: str | Path | DataRoot, refined: bool = True, max_cached_maps: int = 2):
        self.root = root if isinstance(root, DataRoot) else DataRoot(root)
        self.root.check()
        self.refined = bool(refined)
        self.max_cached_maps = max(1, int(max_cached_maps))
        self._episodes: dict[tuple[str, str | None], list[Episode]] = {}
        self._objects_json = None  # objects.json as read, kept until every map's records are checked
        self._map_objects: dict[str, dict[int, CityObject]] = {}  # the maps checked so far
        self._all_maps_checked = False  # `objects` ran: _map_objects holds every map of the file
        self._descriptions = None
        self._landmarks: dict[str, dict[str, CityObject]] = {}
        self._rasters: OrderedDict[str, MapRaster] = OrderedDict()
        self._renderers: dict[str, object] = {}
        self._difficulty: dict[str, dict[tuple, str]] = {}

    def __repr__(self) -> str:
        return f"CityNavDataset({str(self.root.path)!r}, refined={self.refined})"

    # -- episodes -------------------------------------------------------------------------------------
    def episodes_path(self, split: str, difficulty: str | None = None) -> Path:
        return self.root.episodes_path(split, difficulty, refined=self.refined)

    def has_split(self, split: str, difficulty: str | None = None) -> bool:
        return self.episodes_path(split, difficulty).exists()

    def splits(self) -> list[str]:
        return [s for s in SPLITS if self.has_split(s)]

    def difficulties(self, split: str) -> list[str]:
        return [d for d in DIFFICULTIES if self.has_split(split, d)]

    def episodes(self, split: str, difficulty: str | None = None) -> list[Episode]:
        """The episodes of a split (or of one difficulty file of it), read once."""
        key = (split, difficulty)
        if key not in self._episodes:
            path = self.episodes_path(split, difficulty)
            if not path.exists():
                which = "refined" if self.refined else "original"
                raise DataRootError(f"no {which} episode file {path} in {self.root.path}")
            self._episodes[key] = load_episodes(path)
        return self._episodes[key]

    def demo_episode(self) -> tuple[str, int]:
        """The episode `--episode demo` names: the manifest's `demo_episode` ("SPLIT:N"), else val_seen:0."""
        manifest = self.root.path / "synth.json"
        if manifest.exists():
            text = json.loads(manifest.read_text(encoding="utf-8")).get("demo_episode")
            if text:
                return episode_ref(str(text))
        return ("val_seen", 0)

    def episode_at(self, split: str, n: int, map_name: str | None = None) -> tuple[str, int, Episode]:
        """The N-th episode of a split (`episode_ref`'s pair; DEMO resolved) as (split, n, episode); a
        clear error when the split has no such episode or `map_name` (a --map given beside it) differs."""
        if split == DEMO:
            split, n = self.demo_episode()
        eps = self.episodes(split)
        if not 0 <= n < len(eps):
            raise HettError(f"--episode {split}:{n}: the split has {len(eps)} episodes (0..{len(eps) - 1})")
        ep = eps[n]
        if map_name is not None and map_name != ep.map_name:
            raise HettError(f"--map {map_name} contradicts --episode {split}:{n}, which is on {ep.map_name}")
        return split, n, ep

    def difficulty_of(self, episode: Episode) -> str | None:
        """easy / medium / hard from the split's difficulty files, None where they do not exist."""
        split = episode.split
        if split not in self._difficulty:
            table = {}
            for d in self.difficulties(split) if split in SPLITS else []:
                for ep in self.episodes(split, d):
                    table[ep.episode_id] = d
            self._difficulty[split] = table
        return self._difficulty[split].get(episode.episode_id)

    # -- objects and descriptions --------------------------------------------------------------------
    def _objects_file(self):
        if self._objects_json is None:
            self._objects_json = read_json_file(self.root.objects_path)
        return self._objects_json

    @property
    def objects(self) -> dict[str, dict[int, CityObject]]:
        """Every map's objects, every record checked; objects.json is read once per dataset."""
        if not self._all_maps_checked:
            whole = objects_from_json(self._objects_file(), self.root.objects_path)
            self._map_objects = {m: self._map_objects.get(m, objs) for m, objs in whole.items()}
            self._all_maps_checked, self._objects_json = True, None
        return self._map_objects

    def map_objects(self, map_name: str) -> dict[int, CityObject]:
        """One map's objects; until every map's are asked for (`objects`), only that map's records are
        checked (a flight needs one map: a third of a second less on the built-in city). UnknownMapError
        naming the map where objects.json has no entry for it."""
        if map_name not in self._map_objects:
            if self._all_maps_checked:
                raise no_entry_error(self.root.objects_path, map_name)
            self._map_objects[map_name] = map_objects_from_json(self._objects_file(), self.root.objects_path,
                                                                map_name)
        return self._map_objects[map_name]

    @property
    def descriptions_path(self) -> Path:
        """Refined: `processed_citynav/processed_descriptions.json` where it exists, else cityrefer's."""
        refined = self.root.path / REFINED_DESCRIPTIONS
        if self.refined and refined.exists():
            return refined
        return self.root.descriptions_path

    @property
    def descriptions(self) -> dict[str, dict[int, list[Description]]]:
        if self._descriptions is None:
            path = self.descriptions_path
            self._descriptions = load_descriptions(path) if path.exists() else {}
        return self._descriptions

    def target(self, episode: Episode) -> CityObject:
        obj = self.map_objects(episode.map_name).get(episode.object_id)
        if obj is None:
            raise FormatError(self.root.objects_path, f"{episode.map_name}/{episode.object_id}", None,
                              f"target object of episode {episode.episode_id} is not in objects.json")
        return obj

    def description(self, episode: Episode) -> Description | None:
        """The extracted phrases of the episode's description, None where there are none."""
        entries = self.descriptions.get(episode.map_name, {}).get(episode.object_id, [])
        i = episode.description_index
        return entries[i] if 0 <= i < len(entries) else None

    def instruction(self, episode: Episode) -> str:
        """The instruction text: the episode's own (the refined set's corrections live there), else objects.json's."""
        if episode.instruction:
            return episode.instruction
        obj = self.target(episode)
        i = episode.description_index
        if 0 <= i < len(obj.descriptions):
            return obj.descriptions[i]
        raise FormatError(self.root.objects_path, f"{episode.map_name}/{episode.object_id}", "descriptions",
                          f"no description {i} for episode {episode.episode_id}")

    def landmark_phrases(self, episode: Episode) -> list[str]:
        d = self.description(episode)
        return [p for p in d.landmarks if p.strip()] if d is not None else []

    def landmarks_of_map(self, map_name: str) -> dict[str, CityObject]:
        """name -> landmark of a map; among landmarks sharing a name the largest polygon is kept."""
        if map_name not in self._landmarks:
            best: dict[str, CityObject] = {}
            for obj in sorted(self.map_objects(map_name).values(), key=lambda o: o.id):
                if not obj.is_landmark:
                    continue
                cur = best.get(obj.name)
                if cur is None or polygon_area_m2(obj.contour) > polygon_area_m2(cur.contour):
                    best[obj.name] = obj
            self._landmarks[map_name] = best
        return self._landmarks[map_name]

    def match_landmark(self, map_name: str, phrase: str) -> CityObject | None:
        """The map's landmark whose name is nearest to phrase in Levenshtein distance (no threshold)."""
        names = self.landmarks_of_map(map_name)
        if not names:
            return None
        best = min(names, key=lambda n: (Levenshtein.distance(phrase, n), n))
        return names[best]

    def landmarks_for(self, episode: Episode) -> list[CityObject]:
        """One matched landmark per extracted phrase, in phrase order (duplicates removed)."""
        out: list[CityObject] = []
        for phrase in self.landmark_phrases(episode):
            obj = self.match_landmark(episode.map_name, phrase)
            if obj is not None and all(o.id != obj.id for o in out):
                out.append(obj)
        return out

    # -- maps -----------------------------------------------------------------------------------------
    def map_names(self) -> list[str]:
        return self.root.map_names()

    def raster(self, map_name: str) -> MapRaster:
        """A map's rasters, loaded on first use and kept in a small LRU cache."""
        if map_name in self._rasters:
            self._rasters.move_to_end(map_name)
            return self._rasters[map_name]
        raster = load_map(self.root, map_name)
        self._rasters[map_name] = raster
        while len(self._rasters) > self.max_cached_maps:
            old, _ = self._rasters.popitem(last=False)
            self._renderers.pop(old, None)
        return raster

    def release_maps(self) -> None:
        """Drop every cached raster and renderer (their memory); a later use loads the map again."""
        self._rasters.clear()
        self._renderers.clear()

    def renderer(self, map_name: str):
        """A render.Renderer for a map, built once per cached raster."""
        from hett_uav.citynav.render import Renderer

        raster = self.raster(map_name)
        r = self._renderers.get(map_name)
        if r is None or r.raster is not raster:
            r = self._renderers[map_name] = Renderer(raster)
        return r

    def ground_level(self, map_name: str) -> float:
        """A map's ground level, from the bounds tables when listed there (no raster load)."""
        b = map_bounds_for(self.root, map_name)
        return b.ground_level_m if b is not None else self.raster(map_name).ground_level_m

    def nav_frame(self, map_name: str) -> NavFrame:
        """The map's 410 m navigation frame, anchored at the raster's (x_min, y_max), at its ground level."""
        r = self.raster(map_name)
        return NavFrame(float(r.x_min), float(r.y_max), float(self.ground_level(map_name)))
