"""`hett-uav data`: make, describe, look at and audit CityNav data roots.

  hett-uav data synth --out DIR [--seed N] [generator size flags]
  hett-uav data info [--data ROOT]
  hett-uav data landmarks [--data ROOT] [--map NAME] [--json]
  hett-uav data render [--data ROOT] --map NAME --pose x,y,z,yaw_rad --out view.png
  hett-uav data show [--data ROOT] --map NAME --out map.png
  hett-uav data audit [--data ROOT] [--json OUT]

ROOT defaults to the built-in synthetic city (generated into the cache on first use); it may also be
given positionally (`hett-uav data info ROOT`), as before.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from hett_uav.errors import HettError

_SYNTH_FIXED = {"out_dir", "out", "seed", "progress"}


def _generator_flags() -> dict[str, bool | int | float | str]:
    """The generator's keyword size flags and their defaults (bool / int / float / str constants), read
    from `generate`'s signature in its source: parsing one file is fast, importing the generator (cv2,
    numpy) is not, and `hett-uav data --help` should not wait for it."""
    import ast
    import importlib.util

    spec = importlib.util.find_spec("hett_uav.citynav.synth")
    if spec is None or not spec.submodule_search_locations:
        return {}
    src = Path(next(iter(spec.submodule_search_locations))) / "build.py"
    try:
        tree = ast.parse(src.read_text(encoding="utf-8"))
    except (OSError, SyntaxError):
        return {}
    fn = next((n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "generate"), None)
    if fn is None:
        return {}
    a = fn.args
    pos = a.posonlyargs + a.args
    pairs = (list(zip(pos[len(pos) - len(a.defaults):], a.defaults, strict=True))
             + list(zip(a.kwonlyargs, a.kw_defaults, strict=True)))
    out = {}
    for arg, default in pairs:
        if arg.arg in _SYNTH_FIXED or not isinstance(default, ast.Constant):
            continue
        if isinstance(default.value, (bool, int, float, str)):
            out[arg.arg] = default.value
    return out


def _add_root(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=None, metavar="ROOT",
                   help="CityNav data root (default: the built-in synthetic city, generated on first use)")
    p.add_argument("root", nargs="?", default=None, metavar="ROOT", help="the same as --data (older spelling)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION", required=True)

    p = sub.add_parser("synth", help="generate a synthetic city in the CityNav format")
    p.add_argument("--out", required=True, type=Path, help="output data root (replaced if it exists)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    flags = p.add_argument_group("generator size flags")
    for name, default in _generator_flags().items():
        flag = "--" + name.replace("_", "-")
        if isinstance(default, bool):
            flags.add_argument(flag, dest=f"gen_{name}", action=argparse.BooleanOptionalAction, default=default)
        else:
            flags.add_argument(flag, dest=f"gen_{name}", type=type(default), default=default,
                               metavar=type(default).__name__.upper(), help=f"(default {default})")

    p = sub.add_parser("info", help="maps, splits and episode counts of a data root")
    _add_root(p)

    p = sub.add_parser("landmarks", help="list the landmark database (named objects of objects.json) per map")
    _add_root(p)
    p.add_argument("--map", dest="map_name", default=None, help="only this map (default: every map)")
    p.add_argument("--json", dest="as_json", action="store_true", help="one JSON list on stdout instead of a table")

    p = sub.add_parser("render", help="render what the drone sees at a pose (RGB | depth)")
    _add_root(p)
    p.add_argument("--map", dest="map_name", default=None, help="map name (default: the root's first map)")
    p.add_argument("--pose", default=None,
                   help="x,y,z,yaw_rad in the map frame (default: map centre, ground + 50 m, facing east)")
    p.add_argument("--out", required=True, type=Path, help="PNG to write")

    p = sub.add_parser("show", help="draw a map: orthophoto, landmark polygons and names, a few episodes")
    _add_root(p)
    p.add_argument("--map", dest="map_name", default=None, help="map name (default: the root's first map)")
    p.add_argument("--out", required=True, type=Path, help="PNG to write")
    p.add_argument("--episodes", type=int, default=5, help="how many episodes of the map to draw (default 5)")
    p.add_argument("--split", default=None, help="split to take episodes from (default: the first with any)")
    p.add_argument("--max-px", type=int, default=1600, help="longest side of the image (default 1600)")
    p.add_argument("--original", action="store_true", help="take episodes from citynav/ instead of the refined set")

    p = sub.add_parser("audit", help="count annotation errors per split (HETT Table 1)")
    _add_root(p)
    p.add_argument("--json", dest="json_out", type=Path, default=None, help="write the full report here")
    p.add_argument("--refined", action="store_true", help="audit the refined set instead of the original")


def _root(args) -> Path:
    """The data root of `--data ROOT` or the positional ROOT (both given and different: refused)."""
    from hett_uav.citynav.cache import ensure_data

    if args.data is not None and args.root is not None and Path(args.data) != Path(args.root):
        raise HettError(f"two data roots given: --data {args.data} and {args.root}; pass one")
    return ensure_data(args.data if args.data is not None else args.root)


def _map_name(root: Path, name: str | None) -> str:
    from hett_uav.citynav.cache import default_map_name
    from hett_uav.citynav.layout import DataRoot

    name = name or default_map_name(root)
    DataRoot(root).require_map(name)
    return name


def _write_png(path: Path, rgb) -> None:
    import cv2

    from hett_uav.io import write_bytes

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise HettError(f"could not encode {path} as PNG")
    try:
        write_bytes(path, buf.tobytes())
    except OSError as exc:
        raise HettError(f"cannot write {path}: {exc.strerror or exc}") from None


def parse_pose(text: str) -> tuple[float, float, float, float]:
    parts = [t.strip() for t in text.split(",")]
    try:
        vals = tuple(float(t) for t in parts)
    except ValueError:
        raise HettError(f"--pose {text!r}: expected four numbers x,y,z,yaw_rad") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise HettError(f"--pose {text!r}: expected four finite numbers x,y,z,yaw_rad, got {len(vals)}")
    return vals  # type: ignore[return-value]


def run(args: argparse.Namespace) -> int:
    return {"synth": _synth, "info": _info, "landmarks": _landmarks, "render": _render, "show": _show,
            "audit": _audit}[args.data_command](args)


def _synth(args) -> int:
    from hett_uav.citynav.cache import generate_into

    kw = {k[4:]: v for k, v in vars(args).items() if k.startswith("gen_")}
    out = generate_into(args.out, progress=not args.no_progress, seed=args.seed, **kw)
    print(f"wrote {out}")
    return 0


def _landmarks(args) -> int:
    """The names an instruction can ground on: map, id, name, type, centroid xy_map, size, descriptions."""
    import json

    from hett_uav.citynav.formats import load_map_objects, load_objects
    from hett_uav.citynav.layout import DataRoot

    root = DataRoot(_root(args))
    if args.map_name is not None:
        root.require_map(args.map_name)
        objects = {args.map_name: load_map_objects(root.objects_path, args.map_name)}
    else:
        objects = load_objects(root.objects_path)
    maps = sorted(objects)
    rows = []
    for m in maps:
        for obj in sorted(objects[m].values(), key=lambda o: o.id):
            if not obj.name.strip():
                continue
            rows.append({"map": m, "id": obj.id, "name": obj.name, "type": obj.object_type,
                         "x_map": round(float(obj.position[0]), 1), "y_map": round(float(obj.position[1]), 1),
                         "size_m": [round(float(v), 1) for v in obj.dimension[:2]],
                         "descriptions": len(obj.descriptions)})
    if args.as_json:
        print(json.dumps(rows))
        return 0
    width = max([len(r["name"]) for r in rows] + [4])
    for m in maps:
        mine = [r for r in rows if r["map"] == m]
        print(f"{m}: {len(mine)} named landmarks")
        for r in mine:
            print(f"  {r['id']:>6}  {r['name']:<{width}}  {r['type']:<14} at ({r['x_map']:.1f}, {r['y_map']:.1f})")
    return 0


def _info(args) -> int:
    from hett_uav.citynav.formats import load_episodes
    from hett_uav.citynav.layout import DIFFICULTIES, SPLITS, DataRoot
    from hett_uav.citynav.raster import map_bounds_for

    root = DataRoot(_root(args))
    maps = root.map_names()
    print(f"data root {root.path}")
    print(f"maps ({len(maps)}):")
    for m in maps:
        b = map_bounds_for(root, m)
        extent = (f"x {b.x_min:.1f}..{b.x_max:.1f}  y {b.y_min:.1f}..{b.y_max:.1f}  ground {b.ground_level_m:.1f} m"
                  if b is not None else "(bounds from its GeoTIFF)")
        print(f"  {m:<24} {extent}")
    print(f"{'split':<14}{'set':<10}{'all':>8}" + "".join(f"{d:>8}" for d in DIFFICULTIES) + "   maps")
    for split in SPLITS:
        for refined in (False, True):
            path = root.episodes_path(split, refined=refined)
            if not path.exists():
                continue
            eps = load_episodes(path)
            per = []
            for d in DIFFICULTIES:
                dp = root.episodes_path(split, d, refined=refined)
                per.append(str(len(load_episodes(dp))) if dp.exists() else "-")
            n_maps = len({e.map_name for e in eps})
            label = "refined" if refined else "original"
            print(f"{split:<14}{label:<10}{len(eps):>8}" + "".join(f"{v:>8}" for v in per) + f"   {n_maps}")
    return 0


def _default_pose(raster) -> tuple[float, float, float, float]:
    from hett_uav.citynav.episodes import fly_altitude

    cx, cy = raster.centre_xy
    return (cx, cy, fly_altitude(raster.ground_level_m), 0.0)


def depth_colour(depth_m, size: int):
    """A depth image (metres) as an RGB picture: nearest = yellow, farthest = purple, 0 (nothing) = black."""
    import cv2
    import numpy as np

    d = cv2.resize(depth_m, (size, size), interpolation=cv2.INTER_NEAREST)
    valid = d > 0
    lo, hi = (float(d[valid].min()), float(d[valid].max())) if valid.any() else (0.0, 1.0)
    scaled = np.zeros(d.shape, np.uint8)
    scaled[valid] = np.clip(255.0 * (hi - d[valid]) / max(hi - lo, 1e-6), 0, 255).astype(np.uint8)
    img = cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS)[..., ::-1].copy()
    img[~valid] = 0
    return img


def depth_colour_bar(depth_m, width: int, height: int = 46):
    """The key of `depth_colour`: the colour ramp from the nearest to the farthest depth, in metres."""
    import cv2
    import numpy as np

    valid = depth_m > 0
    lo, hi = (float(depth_m[valid].min()), float(depth_m[valid].max())) if valid.any() else (0.0, 1.0)
    ramp = np.linspace(255, 0, width).astype(np.uint8)[None, :].repeat(14, axis=0)
    bar = np.full((height, width, 3), 255, np.uint8)
    bar[4:18] = cv2.applyColorMap(ramp, cv2.COLORMAP_VIRIDIS)[..., ::-1]
    font, aa = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA
    cv2.putText(bar, f"{lo:.0f} m (near)", (2, 36), font, 0.42, (0, 0, 0), 1, aa)
    far = f"(far) {hi:.0f} m"
    (tw, _), _ = cv2.getTextSize(far, font, 0.42, 1)
    cv2.putText(bar, far, (width - tw - 2, 36), font, 0.42, (0, 0, 0), 1, aa)
    return bar


def _render(args) -> int:
    import numpy as np

    from hett_uav.citynav.raster import load_map
    from hett_uav.citynav.render import RGB_SIZE, Renderer

    root = _root(args)
    name = _map_name(root, args.map_name)
    raster = load_map(root, name)
    x, y, z, yaw = parse_pose(args.pose) if args.pose else _default_pose(raster)
    if not raster.contains_xy(x, y):
        b = raster.bounds
        raise HettError(f"--pose x,y = {x:.1f},{y:.1f} is outside map {name} "
                        f"(x {b[0]:.1f}..{b[2]:.1f}, y {b[1]:.1f}..{b[3]:.1f})")
    if z <= raster.ground_level_m:
        raise HettError(f"--pose z = {z:.1f} m is not above the ground level {raster.ground_level_m:.1f} m of {name}")
    obs = Renderer(raster).render(x, y, z, yaw)
    gap = np.full((RGB_SIZE, 8, 3), 255, np.uint8)
    views = np.concatenate([obs.rgb, gap, depth_colour(obs.depth_m, RGB_SIZE)], axis=1)
    bar = depth_colour_bar(obs.depth_m, RGB_SIZE)
    key = np.full((bar.shape[0], views.shape[1], 3), 255, np.uint8)
    key[:, RGB_SIZE + 8:] = bar
    _write_png(args.out, np.concatenate([views, key], axis=0))
    print(f"wrote {args.out} (map {name}, pose {x:.1f},{y:.1f},{z:.1f},{yaw:.3f}; left RGB, right depth)")
    return 0


def _show(args) -> int:
    import cv2
    import numpy as np

    from hett_uav.citynav.dataset import CityNavDataset
    from hett_uav.citynav.episodes import reference_path

    root = _root(args)
    name = _map_name(root, args.map_name)
    if args.max_px < 64:
        raise HettError(f"--max-px {args.max_px}: must be at least 64")
    ds = CityNavDataset(root, refined=not args.original)
    raster = ds.raster(name)
    h, w = raster.shape
    scale = min(1.0, args.max_px / max(h, w))
    img = cv2.resize(raster.rgb, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    img = np.ascontiguousarray(img)

    def px(points_xy):
        pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        r, c = raster.xy_to_rc(pts[:, 0], pts[:, 1])
        return np.stack([(c + 0.5) * scale, (r + 0.5) * scale], axis=1).round().astype(np.int32)

    font, fs = cv2.FONT_HERSHEY_SIMPLEX, max(0.35, 0.45 * img.shape[1] / 1600)
    landmarks = ds.landmarks_of_map(name)
    for obj in landmarks.values():
        if len(obj.contour) >= 3:
            cv2.polylines(img, [px(obj.contour)], True, (255, 230, 0), 2, cv2.LINE_AA)
    for obj in landmarks.values():
        if obj.contour:
            cx, cy = px(obj.contour).mean(axis=0)
            (tw, th), _ = cv2.getTextSize(obj.name, font, fs, 1)
            # centred on the landmark, but kept inside the picture (a name at the edge is not cut off)
            org = (int(min(max(2, cx - tw / 2), img.shape[1] - tw - 2)), int(min(max(th + 2, cy + th / 2),
                                                                                 img.shape[0] - 4)))
            for colour, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
                cv2.putText(img, obj.name, org, font, fs, colour, thick, cv2.LINE_AA)

    splits = [args.split] if args.split else ds.splits()
    drawn = 0
    colours = [(255, 60, 60), (60, 200, 255), (255, 120, 255), (120, 255, 120), (255, 170, 40)]
    for split in splits:
        for ep in ds.episodes(split):
            if drawn >= args.episodes:
                break
            if ep.map_name != name:
                continue
            col = colours[drawn % len(colours)]
            cv2.polylines(img, [px([p[:2] for p in ep.poses()])], False, col, 2, cv2.LINE_AA)
            cv2.polylines(img, [px([p[:2] for p in reference_path(ep)])], False, col, 1, cv2.LINE_AA)
            s = px([ep.start_pose()[:2]])[0]
            t = px([ep.target_xy])[0]
            cv2.circle(img, tuple(int(v) for v in s), 5, col, -1, cv2.LINE_AA)
            cv2.drawMarker(img, tuple(int(v) for v in t), col, cv2.MARKER_STAR, 14, 2, cv2.LINE_AA)
            cv2.circle(img, tuple(int(v) for v in t), max(2, int(round(20.0 / raster.res_m * scale))), col, 1,
                       cv2.LINE_AA)
            drawn += 1
    _write_png(args.out, np.concatenate([img, _show_legend(img.shape[1], colours[:max(1, drawn)])], axis=0))
    print(f"wrote {args.out} (map {name}: {len(landmarks)} landmarks, {drawn} episodes; "
          f"dot = start, star = target with its 20 m success circle)")
    return 0


def _show_legend(width: int, colours: list):
    """The key of `data show`, as a band under the map: what the outlines, lines and marks are."""
    import cv2
    import numpy as np

    font, aa = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA
    band = np.full((58, width, 3), 25, np.uint8)
    cv2.rectangle(band, (10, 10), (28, 24), (255, 230, 0), 2)
    cv2.putText(band, "landmark (name inside)", (36, 23), font, 0.45, (235, 235, 235), 1, aa)
    x = 230
    for k, col in enumerate(colours):
        cv2.line(band, (x + 14 * k, 17), (x + 14 * k + 10, 17), col, 3)
    x += 14 * len(colours) + 6
    cv2.putText(band, "one colour per episode:", (x, 23), font, 0.45, (235, 235, 235), 1, aa)
    items = [("thick = recorded path", None), ("thin = reference path", None), ("dot = start", "dot"),
             ("star + ring = target, 20 m", "star")]
    x, y = 10, 48
    for text, mark in items:
        if mark == "dot":
            cv2.circle(band, (x + 5, y - 5), 5, colours[0], -1, aa)
            x += 14
        elif mark == "star":
            cv2.drawMarker(band, (x + 6, y - 5), colours[0], cv2.MARKER_STAR, 12, 2, aa)
            x += 16
        cv2.putText(band, text, (x, y), font, 0.45, (235, 235, 235), 1, aa)
        (tw, _), _ = cv2.getTextSize(text, font, 0.45, 1)
        x += tw + 22
    return band


def _audit(args) -> int:
    from hett_uav.citynav.audit import audit, write_report

    root = _root(args)
    report = audit(root, refined=args.refined)
    print(f"annotation audit of {root} ({'refined' if args.refined else 'original'} set)")
    print(report.table())
    if args.json_out is not None:
        try:
            write_report(args.json_out, report)
        except OSError as exc:
            raise HettError(f"cannot write {args.json_out}: {exc.strerror or exc}") from None
        print(f"wrote {args.json_out}")
    return 0
