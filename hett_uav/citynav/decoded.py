"""Decoded maps of the built-in city, kept as .npy files and memory-mapped on the next load.

Starting the simulator used to decode the map's PNG and GeoTIFF and build the renderer's pyramid each
time (about 0.8 s of CPU for a built-in map). The first start on a map saves the decoded arrays (the
raster and every pyramid level, exactly as `load_map` and `Renderer` compute them) under
`ROOT/decoded/MAP-KEY/`; later starts map them read-only, so only the pages a camera frame touches are
read. KEY digests this format's version and the size and modification time of the map's source files
(PNG, GeoTIFF, bounds table), so a regenerated or edited map is decoded afresh.

Only data roots inside the hett-uav cache (`cache.cache_dir()`, where the built-in city lives) get a
cache: nothing is written into a user's own CityNav folder. Elsewhere `load_map_fast` is `load_map`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from hett_uav.citynav.layout import DataRoot
from hett_uav.citynav.raster import MapRaster, load_map

#: bump when what is stored, or how a pyramid level is computed, changes
FORMAT = 1
META = "meta.json"


def _owned(root: Path) -> bool:
    from hett_uav.citynav.cache import cache_dir

    try:
        return root.resolve().is_relative_to(cache_dir().resolve())
    except OSError:
        return False


def cache_folder(root: str | Path | DataRoot, name: str) -> Path | None:
    """Where map `name` of `root` is (or would be) cached; None for a root outside the hett-uav cache."""
    root = root if isinstance(root, DataRoot) else DataRoot(root)
    if not _owned(root.path):
        return None
    digest = hashlib.sha256(f"format {FORMAT}\n{name}\n".encode())
    for src in (root.rgb_path(name), root.height_path(name), root.bounds_path):
        try:
            st = src.stat()
            digest.update(f"{src.name} {st.st_size} {st.st_mtime_ns}\n".encode())
        except OSError:
            digest.update(f"{src.name} missing\n".encode())
    return root.path / "decoded" / f"{name}-{digest.hexdigest()[:16]}"


def _read(folder: Path, name: str, levels: int) -> tuple[MapRaster, list[np.ndarray], list[np.ndarray]] | None:
    try:
        meta = json.loads((folder / META).read_text(encoding="utf-8"))
        if meta.get("format") != FORMAT or meta.get("name") != name or meta.get("levels_asked") != levels:
            return None
        rgb = [np.load(folder / f"rgb{i}.npy", mmap_mode="r") for i in range(meta["levels"])]
        height = [np.load(folder / f"height{i}.npy", mmap_mode="r") for i in range(meta["levels"])]
        height_m = np.load(folder / "height_m.npy", mmap_mode="r")
    except (OSError, ValueError, KeyError, TypeError):
        return None
    raster = MapRaster(name, rgb[0], height_m, meta["x_min"], meta["y_max"], meta["res_m"], meta["ground_level_m"])
    return raster, rgb, height


def _write(folder: Path, raster: MapRaster, levels: int, rgb: list[np.ndarray], height: list[np.ndarray]) -> None:
    """Stage everything in a sibling temp folder, then rename it into place (a reader never sees half)."""
    from hett_uav.citynav.cache import remove_stale_temps

    folder.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(folder)  # left by a writer that was killed
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.{os.getpid()}.", dir=folder.parent))
    try:
        for i, (a, h) in enumerate(zip(rgb, height, strict=True)):
            np.save(tmp / f"rgb{i}.npy", np.ascontiguousarray(a))
            np.save(tmp / f"height{i}.npy", np.ascontiguousarray(h))
        np.save(tmp / "height_m.npy", np.ascontiguousarray(raster.height_m))
        meta = {"format": FORMAT, "name": raster.name, "levels_asked": levels, "levels": len(rgb),
                "x_min": raster.x_min, "y_max": raster.y_max, "res_m": raster.res_m,
                "ground_level_m": raster.ground_level_m}
        (tmp / META).write_text(json.dumps(meta), encoding="utf-8")
        if folder.exists() and _read(folder, raster.name, levels) is None:
            shutil.rmtree(folder, ignore_errors=True)  # a damaged copy (a killed writer, a full disk)
        os.rename(tmp, folder)  # fails if another process got there first: its copy is as good
    except OSError:
        pass
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for old in folder.parent.glob(f"{raster.name}-*"):  # earlier decodings of a map that has changed since
        if old != folder and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)


def load_map_and_pyramid(root: str | Path | DataRoot, name: str, levels: int = 5):
    """(MapRaster, renderer pyramid) of one map: memory-mapped from the cache when the map is cached,
    else decoded (and, for a root inside the hett-uav cache, saved for the next load)."""
    from hett_uav.citynav.render import build_pyramid

    root = root if isinstance(root, DataRoot) else DataRoot(root)
    folder = cache_folder(root, name)
    if folder is not None and (hit := _read(folder, name, levels)) is not None:
        return hit[0], (hit[1], hit[2])
    raster = load_map(root, name)
    pyramid = build_pyramid(raster, levels)
    if folder is not None:
        _write(folder, raster, levels, *pyramid)
    return raster, pyramid

