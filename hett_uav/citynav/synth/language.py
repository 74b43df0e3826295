"""Referring expressions for targets, the phrases extracted from them, and the annotation errors of HETT's Table 1.

A description names one landmark (a named object of the map), a spatial relation to it and the
target's attributes, so that the landmark gives the region and only looking tells the target from its
same-type neighbours. `Phrases` is what an extractor returns (target, landmarks, surroundings); the clean
version is the refined annotation, `inject` makes the original (noisy) one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from rapidfuzz.distance import Levenshtein
from shapely.geometry import Polygon

from hett_uav.citynav.synth.plan import Item, Plan

ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth", "tenth",
            "eleventh", "twelfth", "thirteenth", "fourteenth", "fifteenth", "sixteenth", "seventeenth",
            "eighteenth", "nineteenth", "twentieth")
OPPOSITE = {"north": "south", "south": "north", "east": "west", "west": "east"}
COMPASS = ("east", "north-east", "north", "north-west", "west", "south-west", "south", "south-east")
BUILDING_NOUNS = {"house": "house", "terraced house": "terraced house", "semi-detached house": "semi-detached house",
                  "terrace": "row of terraced houses", "flats": "block of flats",
                  "office": "office building", "clubhouse": "clubhouse", "pavilion": "pavilion",
                  "school": "school building", "hall": "hall", "shop": "shop", "pub": "pub", "civic": "building",
                  "church": "church", "college": "college building", "hotel": "hotel"}
GENERIC = {"shop": "the shop", "pub": "the pub", "civic": "the public building", "church": "the church",
           "school": "the school", "college": "the old college", "office": "the office block", "hotel": "the hotel",
           "hall": "the hall", "park": "the park", "recreation ground": "the playing field",
           "parking": "the car park"}

#: HETT Table 1: error counts per split, and the original split sizes they were counted in (CityNav).
TABLE1_COUNTS = {
    "train_seen": {"missing": 314, "minor": 5021, "major": 311, "deletion": 124},
    "val_seen": {"missing": 17, "minor": 647, "major": 53, "deletion": 28},
    "val_unseen": {"missing": 17, "minor": 569, "major": 67, "deletion": 129},
    "test_unseen": {"missing": 417, "minor": 890, "major": 114, "deletion": 30},
}
ORIGINAL_SPLIT_SIZES = {"train_seen": 22002, "val_seen": 2498, "val_unseen": 2826, "test_unseen": 5311}
ERROR_KINDS = ("missing", "minor", "major", "deletion")


def table1_rates() -> dict[str, dict[str, float]]:
    """Fraction of each split's original episodes with each error kind (HETT Table 1 / split size)."""
    return {s: {k: c / ORIGINAL_SPLIT_SIZES[s] for k, c in counts.items()} for s, counts in TABLE1_COUNTS.items()}


@dataclass
class Phrases:
    target: str
    landmarks: list[str]
    surroundings: list[str] = field(default_factory=list)


@dataclass
class Referral:
    """One description of a target: the text and its extracted phrases (both clean)."""

    text: str
    phrases: Phrases
    landmark: str
    generic: str  # the landmark-free reference used when the description loses its landmark


def compass_word(dx: float, dy: float) -> str:
    ang = math.atan2(dy, dx)
    return COMPASS[int(round(ang / (math.pi / 4))) % 8]


def relation(plan: Plan, target: Item, lm: Item, rng) -> str:
    """A relation phrase from the landmark to the target: 'north of', 'next to', 'across the road from' ..."""
    tx, ty = target.centre
    lx, ly = lm.centre
    comp = compass_word(tx - lx, ty - ly)
    same_block = target.attrs.get("block") == lm.attrs.get("block")
    gap = Polygon(target.poly).distance(Polygon(lm.poly))
    roll = rng.random()
    if not same_block and gap < 30.0 and roll < 0.45:
        return "across the road from"
    if gap < 6.0 and roll < 0.4:
        return "next to"
    if same_block and gap < 25.0 and roll > 0.85 and lm.kind == "Building":
        return "behind"
    if roll < 0.15:
        return f"to the {comp} of"
    if roll > 0.92 and gap < 40:
        return "near"
    return f"{comp} of"


def _size_word(plan: Plan, target: Item) -> str:
    same = [it for it in plan.items if it.kind == "Building" and it.attrs.get("block") == target.attrs.get("block")]
    areas = sorted(it.attrs["footprint_m2"] for it in same)
    if len(areas) < 3:
        return "large " if target.attrs["footprint_m2"] > 400 else ""
    med = areas[len(areas) // 2]
    a = target.attrs["footprint_m2"]
    return "large " if a > 1.3 * med else "small " if a < 0.75 * med else ""


def _cap(s: str) -> str:
    return s[:1].upper() + s[1:]


def _lot_phrase(lm: Item) -> str:
    """How a description names the lot a car stands in, given the landmark."""
    if lm.kind == "Parking":
        return lm.name if lm.name.endswith("car park") else f"the {lm.name} parking lot"
    return f"the {lm.name} parking lot"


def describe(plan: Plan, target: Item, lm: Item, k: int, rng) -> Referral:
    """The k-th description of a target relative to landmark lm (k selects the wording family)."""
    rel = relation(plan, target, lm, rng)
    name = lm.name
    cat = lm.attrs.get("category", "")
    generic = GENERIC.get(cat, "the building" if lm.kind == "Building" else "the area")
    a = target.attrs
    if target.kind == "Car":
        colour, vtype = a["colour"], a["vtype"]
        noun = "car" if vtype in ("car", "hatchback") and rng.random() < 0.7 else vtype
        if a.get("aisle") and lm.name in a.get("lot_landmarks", ()):
            # count from the nearer end, as people do ("the third car from the east")
            ia, ic, a_from, c_from = a["aisle"], a["aisle_pos"], a["aisle_from"], a["car_from"]
            if ia > (a["n_aisles"] + 1) // 2:
                ia, a_from = a["n_aisles"] - ia + 1, OPPOSITE[a_from]
            if ic > (a["aisle_len"] + 1) // 2:
                ic, c_from = a["aisle_len"] - ic + 1, OPPOSITE[c_from]
            plain = a["aisle"] <= 8 and a["aisle_pos"] <= 10
            choices = [
                ((f"The {colour} {noun} that is the {ORDINALS[a['aisle_pos'] - 1]} car in the "
                  f"{ORDINALS[a['aisle'] - 1]} aisle of {_lot_phrase(lm)}.") if plain else
                 (f"The {colour} {noun} that is the {ORDINALS[ic - 1]} car from the {c_from} in the "
                  f"{ORDINALS[ia - 1]} aisle from the {a_from} of {_lot_phrase(lm)}."), ["aisle", "parking lot"]),
                (f"In {_lot_phrase(lm)}, go to the {ORDINALS[ia - 1]} aisle from the {a_from}; the target "
                 f"is the {ORDINALS[ic - 1]} vehicle from the {c_from}, a {colour} {noun}.", ["aisle", "parking lot"]),
                (f"A {colour} {noun} parked in {_lot_phrase(lm)}, between a {a['left_colour']} car and a "
                 f"{a['right_colour']} car in the {ORDINALS[ia - 1]} row from the {a_from}.",
                 [f"{a['left_colour']} car", f"{a['right_colour']} car"]),
                (f"{_cap(colour)} {noun}, {ORDINALS[ic - 1]} from the {c_from} in the {ORDINALS[ia - 1]} row "
                 f"from the {a_from} of parked cars at {name}.", ["parked cars"]),
            ]
        else:
            where = "parked on the street" if a.get("place") == "street" else "in the parking lot"
            choices = [
                (f"The {colour} {noun} {where} {rel} {name}.",
                 ["street" if a.get("place") == "street" else "parking lot"]),
                (f"A {colour} {noun} {rel} {name}, next to a {a['left_colour']} car.", [f"{a['left_colour']} car"]),
                (f"Look {rel} {name}: the target is a {colour} {noun} {where}.", ["street" if a.get("place") == "street"
                                                                               else "parking lot"]),
                (f"{_cap(rel)} {name} there is a {colour} {noun} parked beside a {a['right_colour']} one.",
                 [f"{a['right_colour']} car"]),
            ]
        target_phrase = f"{colour} {noun}"
    elif target.kind == "Building":
        roof, rtype = a["roof_colour"], a["roof_type"]
        noun = BUILDING_NOUNS.get(a.get("category", ""), "building")
        size = _size_word(plan, target)
        shape = f"{a['shape']} " if a["shape"] in ("L-shaped", "U-shaped") else ""
        tall = "tall " if target.height_m >= 20 else "low " if target.height_m <= 6 else ""
        choices = [
            (f"The {size}{noun} with a {roof} roof {rel} {name}.", ["roof"]),
            (f"A {tall}{shape}building with a {rtype} {roof} roof, {rel} {name}.", ["roof"]),
            (f"{_cap(rel)} {name} stands a {size}{noun}; its roof is {roof} and {rtype}.", ["roof"]),
            (f"Find the {noun} {rel} {name} that has a {roof} {rtype} roof, on {a.get('street', 'the street')}.",
             [a.get("street", "street")]),
        ]
        target_phrase = f"{size}{noun} with a {roof} roof".strip()
    else:
        noun = a.get("category", "parking lot" if target.kind == "Parking" else "ground")
        if target.kind == "Parking":
            noun = "car park" if rng.random() < 0.5 else "parking lot"
        surface = f"{a['surface']} " if a.get("surface") else ""
        choices = [
            (f"The {surface}{noun} {rel} {name}.", []),
            (f"A {surface}{noun} {rel} {name}, surrounded by trees and roads.", ["trees", "roads"]),
            (f"{_cap(rel)} {name} you will find the {surface}{noun}.", []),
            (f"Fly to the {noun} {rel} {name}.", []),
        ]
        target_phrase = f"{surface}{noun}"
    text, surroundings = choices[k % len(choices)]
    return Referral(text, Phrases(target_phrase, [name], list(surroundings)), name, generic)


# -- errors ------------------------------------------------------------------------------------------

_KEYS = "qwertyuiopasdfghjklzxcvbnm"


def typo(word: str, rng) -> str:
    """One keyboard slip in a word: swap, drop, double or substitute a letter (never a no-op)."""
    letters = [i for i, ch in enumerate(word) if ch.isalpha()]
    if len(letters) < 3:
        return word + word[-1:]
    for _ in range(10):
        i = letters[int(rng.integers(1, len(letters)))]
        op = int(rng.integers(4))
        if op == 0 and i + 1 < len(word) and word[i + 1].isalpha() and word[i] != word[i + 1]:
            out = word[:i] + word[i + 1] + word[i] + word[i + 2:]
        elif op == 1:
            out = word[:i] + word[i + 1:]
        elif op == 2:
            out = word[:i] + word[i] + word[i:]
        else:
            ch = _KEYS[int(rng.integers(len(_KEYS)))]
            out = word[:i] + (ch.upper() if word[i].isupper() else ch) + word[i + 1:]
        if out != word:
            return out
    return word + word[-1]


def typo_phrase(phrase: str, rng) -> str:
    words = phrase.split(" ")
    idx = [i for i, w in enumerate(words) if sum(ch.isalpha() for ch in w) >= 3] or [0]
    i = idx[int(rng.integers(len(idx)))]
    words[i] = typo(words[i], rng)
    return " ".join(words)


def nearest_landmark(phrase: str, names: list[str]) -> str:
    """The official matching: the landmark name at the smallest Levenshtein distance (no threshold)."""
    return min(names, key=lambda n: (Levenshtein.distance(phrase.lower(), n.lower()), n))


def inject(kind: str, ref: Referral, landmark_names: list[str], rng) -> tuple[str, Phrases]:
    """(original text, original phrases) of a description carrying one error of `kind`."""
    ph = Phrases(ref.phrases.target, list(ref.phrases.landmarks), list(ref.phrases.surroundings))
    text = ref.text
    if kind == "missing":
        ph.landmarks = []
    elif kind == "minor":
        where = rng.random()
        if where < 0.55 or where >= 0.85:
            for _ in range(8):
                noisy = typo_phrase(ref.landmark, rng)
                if noisy != ref.landmark and nearest_landmark(noisy, landmark_names) == ref.landmark:
                    ph.landmarks = [noisy]
                    break
            else:
                ph.landmarks = [ref.landmark.lower()] if ref.landmark.lower() != ref.landmark else [ref.landmark + "s"]
        if where >= 0.55 and ref.landmark in text and rng.random() < 0.5:
            text = text.replace(ref.landmark, typo_phrase(ref.landmark, rng), 1)
        elif where >= 0.55:
            words = text.split(" ")
            lm_words = set(ref.landmark.split(" "))
            idx = [i for i, w in enumerate(words) if sum(ch.isalpha() for ch in w) >= 4 and w not in lm_words]
            if idx:
                i = idx[int(rng.integers(len(idx)))]
                words[i] = typo(words[i], rng)
                text = " ".join(words)
            else:
                text = text.replace(" the ", " teh ", 1) if " the " in text else text + "."
    elif kind == "major":
        others = [n for n in landmark_names if n != ref.landmark and n not in text]
        ph.landmarks = [others[int(rng.integers(len(others)))]] if others else []
    elif kind == "deletion":
        text = ref.text.replace(ref.landmark, ref.generic).replace("the the ", "the ").replace("The the ", "The ")
        text = text.replace(" of the car park parking lot", " of the car park")
        ph.landmarks = [ref.generic.removeprefix("the ")]
    else:
        raise ValueError(f"unknown error kind {kind!r}; expected one of {', '.join(ERROR_KINDS)}")
    return text, ph
