"""Grounding free text: which of a map's named landmarks an instruction mentions.

A landmark is mentioned when either
* its whole name appears in the instruction up to typos (rapidfuzz `partial_ratio` of the normalised
  name against the normalised text >= `full_threshold`), or
* one of its distinctive words (4+ letters, not a generic word such as "street" or "hall") matches a
  word of the instruction within `word_threshold` (a partial name: "the Merton" -> "Merton Hall").
Word matches that a full-name match already explains are not counted again, so "Merton Hall" does not
also pull in "Merton Road"; a name matched only as part of a longer matched name ("Aldi" in "Aldi car
park") is dropped. No match at all is a GroundingError naming the nearest known landmarks.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from rapidfuzz import fuzz, process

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
        for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1]):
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
    return abs(sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1]))) / 2.0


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
        names = [o.name for o in marks]
        nearest = process.extract(instruction, names, scorer=fuzz.WRatio, limit=3,
                                  processor=lambda s: normalise(s))
        listing = ", ".join(f"'{n}'" for n, _, _ in nearest)
        raise GroundingError(
            f"the instruction mentions no landmark of {map_name}; nearest known landmarks: {listing} "
            f"({len(names)} named landmarks on this map)")
    return sorted(found.values(), key=lambda g: (-g.score, -len(g.name)))
