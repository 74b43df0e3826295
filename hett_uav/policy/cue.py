"""What the instruction says the target looks like: its kind and its colour in the built-in city's palettes.

    cue = parse_target("the red car parked north of the hall")   # TargetCue("Car", "red", (168, 32, 30))

The training-free rule agent (`policy.rule`) detects this cue; the view path (`policy.viewpath`) can take
each pixel's distance to it as an input channel. The colour prototypes are the built-in city's palettes
(`citynav.synth.plan`): on real CityNav imagery they would have to be calibrated.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

VEHICLE_NOUNS = ("car", "hatchback", "suv", "van", "vehicle")


def car_palette() -> dict[str, tuple[int, int, int]]:
    from hett_uav.citynav.synth.plan import CAR_COLOURS

    return dict(CAR_COLOURS)


def roof_palette() -> dict[str, tuple[int, int, int]]:
    from hett_uav.citynav.synth.plan import ROOF_COLOURS

    return dict(ROOF_COLOURS)


@dataclass(frozen=True)
class TargetCue:
    """What the instruction says the target looks like: kind ("Car" / "Building") and colour, or
    none."""

    kind: str | None
    colour: str | None
    rgb: tuple[int, int, int] | None = None


def _colour_alternation(names: Sequence[str]) -> str:
    return "|".join(re.escape(n) for n in sorted(names, key=len, reverse=True))


def parse_target(instruction: str) -> TargetCue:
    """The described target's kind and colour (longest colour names first: "dark blue" before
    "blue")."""
    text = " ".join(
        instruction.lower().replace(",", " , ").replace(".", " . ").replace(";", " ; ").split()
    )
    roofs = roof_palette()
    rc = _colour_alternation(roofs)
    m = re.search(rf"\b({rc}) (?:[a-z-]+ )?roof\b", text) or re.search(rf"\broof is ({rc})\b", text)
    if m:
        return TargetCue("Building", m.group(1), roofs[m.group(1)])
    cars = car_palette()
    cc = _colour_alternation(cars)
    nouns = "|".join(VEHICLE_NOUNS)
    m = re.search(rf"\btarget is [^.;]*?\b({cc}) (?:{nouns})\b", text) or re.search(
        rf"\b({cc}) (?:{nouns})\b", text
    )
    if m:
        return TargetCue("Car", m.group(1), cars[m.group(1)])
    return TargetCue(None, None)
