"""Render latency per observation (RGB 224 + depth 256, one core) and load time of a full 4001 x 4001 map.

    python bench/bench_render.py [--renders 500] [--root ROOT --map NAME]

Builds a full-size map (orthophoto with pixel noise, so PNG decoding is not flattered, and a float32
height GeoTIFF with GDAL tags, zlib) in a temporary data root, or takes ROOT's map NAME, times
`raster.load_map` on it, then renders observations at random poses 50 m above ground (plus some at 20 m
and 100 m) with OpenCV and torch limited to one thread. Target: under 2 ms each.
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import tifffile

from hett_uav.citynav.layout import DataRoot
from hett_uav.citynav.raster import load_map, write_rgb_png
from hett_uav.citynav.render import Renderer

NAME = "benchtown_block_1"
SIZE_PX = 4001


def _one_thread() -> None:
    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def build_map(root: Path, seed: int = 0) -> None:
    """A 4001 x 4001 map: noise texture with blocky 'buildings' of random heights and colours."""
    rng = np.random.default_rng(seed)
    rgb = cv2.resize(rng.integers(60, 140, (500, 500, 3), dtype=np.uint8), (SIZE_PX, SIZE_PX),
                     interpolation=cv2.INTER_LINEAR)
    rgb += rng.integers(0, 24, rgb.shape, dtype=np.uint8)
    height = np.full((SIZE_PX, SIZE_PX), 10.0, np.float32)
    for _ in range(400):
        r, c = rng.integers(0, SIZE_PX - 300, 2)
        h, w = rng.integers(80, 300, 2)
        rgb[r:r + h, c:c + w] = rng.integers(0, 255, 3)
        height[r:r + h, c:c + w] = 10.0 + rng.uniform(3, 60)
    write_rgb_png(DataRoot(root).rgb_path(NAME), rgb)
    geokeys = (1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3076, 0, 1, 9001)
    tags = [(33550, "d", 3, (0.1, 0.1, 0.0), False), (33922, "d", 6, (0, 0, 0, 0.0, 400.1, 0), False),
            (34735, "H", len(geokeys), geokeys, False), (42113, "s", 0, "-9999", False)]
    tifffile.imwrite(DataRoot(root).height_path(NAME), height, photometric="minisblack", extratags=tags,
                     compression="zlib", compressionargs={"level": 1})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--renders", type=int, default=500)
    ap.add_argument("--root", type=Path, default=None, help="time this data root's map instead of a built one")
    ap.add_argument("--map", dest="map_name", default=None, help="map of --root (default: its first)")
    args = ap.parse_args()
    _one_thread()
    with tempfile.TemporaryDirectory() as tmp:
        t_build = None
        if args.root is not None:
            root, name = args.root, args.map_name or DataRoot(args.root).map_names()[0]
        else:
            root, name = Path(tmp) / "root", NAME
            t0 = time.perf_counter()
            build_map(root)
            t_build = time.perf_counter() - t0
        loads = []
        for _ in range(3):
            t0 = time.perf_counter()
            raster = load_map(root, name)
            loads.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        renderer = Renderer(raster)
        t_pyr = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    g = raster.ground_level_m
    x0, y0, x1, y1 = raster.bounds
    poses = [(rng.uniform(x0 + 50, x1 - 50), rng.uniform(y0 + 50, y1 - 50), g + alt, rng.uniform(-math.pi, math.pi))
             for alt in [50.0] * args.renders + [20.0] * 50 + [100.0] * 50]
    for p in poses[:20]:
        renderer.render(*p)  # warm-up
    times = {50.0: [], 20.0: [], 100.0: []}
    for p in poses:
        t0 = time.perf_counter()
        renderer.render(*p)
        times[round(p[2] - g, 1)].append(time.perf_counter() - t0)
    mb = (raster.rgb.nbytes + raster.height_m.nbytes) / 2 ** 20
    h, w = raster.shape
    origin = f"built in {t_build:.1f} s" if t_build is not None else f"{name} of {root}"
    print(f"map {w} x {h} px ({mb:.0f} MB in memory), {origin}")
    print(f"load_map (PNG + float32 GeoTIFF, zlib): best {min(loads):.2f} s, mean {statistics.mean(loads):.2f} s")
    print(f"Renderer pyramid build: {t_pyr:.2f} s")
    print("render (RGB 224 + depth 256), 1 thread:")
    for alt, ts in times.items():
        ms = sorted(1000 * t for t in ts)
        print(f"  {alt:5.0f} m above ground: n={len(ms):4d}  median {statistics.median(ms):.3f} ms  "
              f"p90 {ms[int(0.9 * (len(ms) - 1))]:.3f} ms  mean {statistics.mean(ms):.3f} ms")
    med = statistics.median(1000 * t for t in times[50.0])
    print(f"target < 2 ms at 50 m: {'met' if med < 2.0 else 'NOT met'} (median {med:.3f} ms)")


if __name__ == "__main__":
    main()
