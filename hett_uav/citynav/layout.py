"""Where each file of a CityNav data root lives (the official layout)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hett_uav.errors import DataRootError, UnknownMapError

SPLITS = ("train_seen", "val_seen", "val_unseen", "test_unseen")
EVAL_SPLITS = ("val_seen", "val_unseen", "test_unseen")
DIFFICULTIES = ("easy", "medium", "hard")


class DataRoot:
    """A CityNav data root: `citynav/`, `processed_citynav/`, `cityrefer/`, `rgbd/`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"DataRoot({str(self.path)!r})"

    def check(self) -> DataRoot:
        """Raise DataRootError unless the root exists and has its objects and rasters."""
        if not self.path.is_dir():
            raise DataRootError(f"data root {self.path} does not exist")
        missing = [p for p in (self.objects_path, self.path / "rgbd") if not p.exists()]
        if missing:
            raise DataRootError(
                f"data root {self.path} is not a CityNav root: missing {', '.join(str(m) for m in missing)}"
            )
        return self

    def episodes_path(self, split: str, difficulty: str | None = None, refined: bool = False) -> Path:
        if split not in SPLITS:
            raise DataRootError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
        if difficulty is not None and difficulty not in DIFFICULTIES:
            raise DataRootError(f"unknown difficulty {difficulty!r}; expected one of {', '.join(DIFFICULTIES)}")
        folder = "processed_citynav" if refined else "citynav"
        suffix = f"_{difficulty}" if difficulty else ""
        return self.path / folder / f"citynav_{split}{suffix}.json"

    @property
    def objects_path(self) -> Path:
        return self.path / "cityrefer" / "objects.json"

    @property
    def descriptions_path(self) -> Path:
        return self.path / "cityrefer" / "processed_descriptions.json"

    @property
    def bounds_path(self) -> Path:
        """Optional bounds table (our addition) for maps not in the published list."""
        return self.path / "rgbd" / "bounds.csv"

    @property
    def manifest_path(self) -> Path:
        """`synth.json`: the built-in generator's manifest of a root it wrote (our addition)."""
        return self.path / "synth.json"

    @property
    def anchors_path(self) -> Path:
        """Optional geodetic anchors (our addition): JSON {map_or_area: {lat_deg, lon_deg, alt_amsl_m}}."""
        return self.path / "rgbd" / "anchors.json"

    def rgb_path(self, map_name: str) -> Path:
        return self.path / "rgbd" / f"{map_name}.png"

    def height_path(self, map_name: str) -> Path:
        return self.path / "rgbd" / f"{map_name}.tif"

    def map_names(self) -> list[str]:
        """Maps with both rasters present, sorted by area then block number."""
        rgbd = self.path / "rgbd"
        if not rgbd.is_dir():
            return []
        names = [p.stem for p in rgbd.glob("*.png") if (rgbd / f"{p.stem}.tif").exists()]
        return sorted(names, key=_map_sort_key)

    def require_map(self, map_name: str) -> None:
        if not (self.rgb_path(map_name).exists() and self.height_path(map_name).exists()):
            known = ", ".join(self.map_names()) or "none"
            raise UnknownMapError(f"map {map_name!r} is not in {self.path} (maps there: {known})")


def _map_sort_key(name: str):
    area, _, block = name.rpartition("_block_")
    return (area, int(block) if block.isdigit() else 1 << 30, name)


#: `--episode demo`: the data root's demo episode (synth.json's `demo_episode`, else val_seen:0)
DEMO = "demo"


def episode_ref(text: str) -> tuple[str, int]:
    """`--episode` as the CLIs read it (an argparse type): SPLIT:N, or `demo` as (DEMO, -1), which
    `CityNavDataset.episode_at` resolves."""
    if text == DEMO:
        return (DEMO, -1)
    split, sep, n = text.partition(":")
    try:
        if not sep or not split:
            raise ValueError
        return split, int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--episode wants SPLIT:N (or demo), e.g. val_seen:3, got {text!r}") \
            from None
