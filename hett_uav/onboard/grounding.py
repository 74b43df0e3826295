"""Grounding free text: which of a map's named landmarks an instruction mentions.

A landmark is mentioned when either
* its whole name appears in the instruction up to typos (rapidfuzz `partial_ratio` of the normalised
  name against the normalised text >= `full_threshold`), or
* one of its distinctive words (4+ letters, not a generic word such as "street" or "hall") matches a
  word of the instruction within `word_threshold` (a partial name: "the Merton" -> "Merton Hall").
Word matches that a full-name match already explains are not counted again, so "Merton Hall" does not
also pull in "Merton Road"; a name matched only as part of a longer matched name ("Aldi" in "Aldi car
park") is dropped. Only when nothing matched so far, a generic word that is the last word of exactly one
landmark's name grounds on it ("near the church" -> "St Mary's Church" when the map has one church);
one that ends several names is refused, naming them. No match at all is a GroundingError naming the
nearest known landmarks and the command that lists them all.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from rapidfuzz import fuzz, process
from rapidfuzz.distance import JaroWinkler

from hett_uav.citynav.formats import CityObject
from hett_uav.errors import HettError

GENERIC_WORDS = frozenset("""
street road lane avenue way drive close court place square hall house building church chapel college school
centre center park garden gardens bridge station tower house the and of st saint north south east west new
old great little upper lower car parking lot ground grounds block green field yard market shop store
""".split())


class GroundingError(HettError):
    """The instruction names no landmark of the map."""


@dataclass(frozen=True)
class GroundedLandmark:
    """A landmark the instruction mentions, with how it matched (score 0-100, matched text)."""

    object_id: int
    name: str
    score: float
    how: str
    contour_xy: tuple[tuple[float, float], ...]
    position_xyz: tuple[float, float, float]

    @property
    def centroid_xy(self) -> tuple[float, float]:
        """The polygon's area centroid (the position if the contour is degenerate)."""
        pts = self.contour_xy
        area2 = cx = cy = 0.0
        for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1], strict=True):
            cross = x0 * y1 - x1 * y0
            area2 += cross
            cx += (x0 + x1) * cross
            cy += (y0 + y1) * cross
        if abs(area2) < 1e-9:
            return self.position_xyz[0], self.position_xyz[1]
        return cx / (3.0 * area2), cy / (3.0 * area2)


def normalise(text: str) -> str:
    return " ".join(re.findall(r"[a-z0-9]+", text.lower().replace("'", "")))


def _distinctive_words(name: str) -> list[str]:
    return [w for w in normalise(name).split() if len(w) >= 4 and w not in GENERIC_WORDS]


def landmarks_of(objects: dict[int, CityObject]) -> list[CityObject]:
    """The named landmarks of one map; for a duplicate name the largest polygon (as the official code)."""
    best: dict[str, CityObject] = {}
    for obj in objects.values():
        if not obj.name.strip():
            continue
        key = normalise(obj.name)
        if key not in best or _area(obj) > _area(best[key]):
            best[key] = obj
    return sorted(best.values(), key=lambda o: o.id)


def _area(obj: CityObject) -> float:
    pts = obj.contour
    return abs(sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1], strict=True))) / 2.0


def _grounded(obj: CityObject, score: float, how: str) -> GroundedLandmark:
    return GroundedLandmark(obj.id, obj.name, round(float(score), 1), how,
                            tuple((float(p[0]), float(p[1])) for p in obj.contour),
                            tuple(float(v) for v in obj.position[:3]))


def ground_instruction(instruction: str, objects: dict[int, CityObject], map_name: str = "the map",
                       full_threshold: float = 88.0, word_threshold: float = 85.0) -> list[GroundedLandmark]:
    """The landmarks `instruction` mentions, best first. None -> GroundingError naming the nearest ones."""
    text = normalise(instruction)
    if not text:
        raise GroundingError("the instruction is empty")
    marks = landmarks_of(objects)
    if not marks:
        raise GroundingError(f"{map_name} has no named landmarks in objects.json to ground an instruction on")
    words = text.split()
    found: dict[int, GroundedLandmark] = {}
    covered: set[str] = set()
    for obj in marks:
        name = normalise(obj.name)
        if len(name) < 4:
            continue
        score = fuzz.partial_ratio(name, text) if len(name) <= len(text) else fuzz.ratio(name, text)
        if score >= full_threshold:
            found[obj.id] = _grounded(obj, score, f"name ~ '{name}'")
            covered.update(_distinctive_words(obj.name))
    # "Aldi" inside a matched "Aldi car park" is the same mention: keep the longer name
    full = {i: normalise(g.name) for i, g in found.items()}
    for i, name in full.items():
        if any(j != i and len(other) > len(name) and f" {name} " in f" {other} " for j, other in full.items()):
            del found[i]
    for obj in marks:
        if obj.id in found or obj.id in full:
            continue
        for w in _distinctive_words(obj.name):
            if w in covered:
                continue
            hit = process.extractOne(w, words, scorer=fuzz.ratio)
            if hit is not None and hit[1] >= word_threshold:
                found[obj.id] = _grounded(obj, hit[1] * 0.9, f"word '{hit[0]}' ~ '{w}'")
                break
    if not found:
        found = _by_head_word(words, marks, map_name, word_threshold)
    if not found:
        listing = ", ".join(f"'{n}'" for n in nearest_names(text, marks))
        raise GroundingError(
            f"the instruction mentions no landmark of {map_name}; nearest known landmarks: {listing} "
            f"({len(marks)} named landmarks on this map; all: hett-uav data landmarks --map {map_name})")
    return sorted(found.values(), key=lambda g: (-g.score, -len(g.name)))


STOP_WORDS = frozenset({"the", "and", "of", "st", "saint", "north", "south", "east", "west", "new", "old",
                        "great", "little", "upper", "lower"})


def _by_head_word(words: list[str], marks: list[CityObject], map_name: str,
                  threshold: float) -> dict[int, GroundedLandmark]:
    """Generic words that end exactly one landmark's name ("church" -> "St Mary's Church")."""
    heads: dict[str, list[CityObject]] = {}
    for obj in marks:
        parts = normalise(obj.name).split()
        if parts and parts[-1] not in STOP_WORDS and len(parts[-1]) >= 4:
            heads.setdefault(parts[-1], []).append(obj)
    found: dict[int, GroundedLandmark] = {}
    for w in words:
        if w in STOP_WORDS or len(w) < 4:
            continue
        hit = process.extractOne(w, list(heads), scorer=fuzz.ratio)
        if hit is None or hit[1] < threshold:
            continue
        owners = heads[hit[0]]
        if len(owners) > 1:
            listing = ", ".join(f"'{o.name}'" for o in owners)
            raise GroundingError(f"'{w}' could be any of {len(owners)} landmarks of {map_name}: {listing}; "
                                 f"name the one you mean")
        found[owners[0].id] = _grounded(owners[0], hit[1] * 0.8, f"only '{hit[0]}' of {map_name}")
    return found


def nearest_names(text: str, marks: list[CityObject], limit: int = 5) -> list[str]:
    """The landmark names closest to `text`: the best word-to-word (Jaro-Winkler: a shared start counts most)
    first, then whole text."""
    words = [w for w in text.split() if w not in STOP_WORDS and len(w) >= 3]

    def score(obj: CityObject) -> tuple[float, float]:
        name = normalise(obj.name)
        best_word = max((JaroWinkler.similarity(w, nw) for nw in name.split() for w in words), default=0.0)
        return best_word, fuzz.WRatio(text, name)

    ranked = sorted(marks, key=lambda o: tuple(-v for v in score(o)) + (o.name,))
    return [o.name for o in ranked[:limit]]
