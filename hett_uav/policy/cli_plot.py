"""`hett-uav plot`: one evaluated episode on the orthophoto (the paper's qualitative figures).

    hett-uav plot --report eval.json --episode birmingham_block_1/12/0 --out ep.png

Drawn: the flown trajectory (yellow), start (green), target with the 20 m success circle (red), the
predicted target g_t of every step (blue to magenta as time goes on, linked in order), the pose where the
fine stage took over (cyan diamond), and the final position (white cross).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hett_uav.errors import HettError

MAX_SIDE_PX = 1000
MARGIN_M = 30.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--report", required=True, metavar="JSON", help="an evaluation report from `hett-uav eval --json`")
    p.add_argument("--episode", metavar="ID", help="episode id (map/object/description); default: --index")
    p.add_argument("--index", type=int, default=0, help="episode index in the report (default 0)")
    p.add_argument("--out", required=True, metavar="PNG")
    p.add_argument("--data", metavar="ROOT", help="data root (default: the one recorded in the report)")


def pick_episode(report: dict, episode_id: str | None, index: int) -> dict:
    eps = report.get("episodes") or []
    if not eps:
        raise HettError("the report has no episodes")
    if episode_id is not None:
        for e in eps:
            if e["episode_id"] == episode_id:
                return e
        raise HettError(f"episode {episode_id!r} is not in the report (e.g. {eps[0]['episode_id']!r})")
    if not 0 <= index < len(eps):
        raise HettError(f"--index {index} outside 0..{len(eps) - 1}")
    return eps[index]


def draw_episode(raster, ep: dict, title: str = "") -> np.ndarray:
    """An RGB image (H, W, 3) uint8 of the episode over the raster's orthophoto."""
    import cv2

    traj = np.asarray(ep["trajectory"], dtype=np.float64)[:, :2]
    goals = np.array([p["goal_xy_map"] for p in ep["predictions"] if "goal_xy_map" in p],
                     dtype=np.float64).reshape(-1, 2)
    target = np.asarray(ep["target_xy"], dtype=np.float64)
    pts = np.concatenate([traj, goals, target[None]])
    x0, y0 = pts.min(0) - MARGIN_M
    x1, y1 = pts.max(0) + MARGIN_M
    r0, c0 = raster.xy_to_rc(x0, y1)
    r1, c1 = raster.xy_to_rc(x1, y0)
    h, w = raster.shape
    r0, c0 = int(max(0, np.floor(r0))), int(max(0, np.floor(c0)))
    r1, c1 = int(min(h, np.ceil(r1))), int(min(w, np.ceil(c1)))
    if r1 - r0 < 2 or c1 - c0 < 2:
        raise HettError(f"episode {ep['episode_id']} lies outside map {raster.name}")
    crop = raster.rgb[r0:r1, c0:c1]
    scale = min(1.0, MAX_SIDE_PX / max(crop.shape[:2]))
    img = cv2.resize(crop, (max(1, int(crop.shape[1] * scale)), max(1, int(crop.shape[0] * scale))),
                     interpolation=cv2.INTER_AREA).copy()

    def px(xy) -> tuple[int, int]:
        r, c = raster.xy_to_rc(xy[0], xy[1])
        return int(round((c + 0.5 - c0) * scale)), int(round((r + 0.5 - r0) * scale))

    m_px = scale / raster.res_m
    cv2.polylines(img, [np.array([px(p) for p in traj], np.int32)], False, (255, 220, 0), 2, cv2.LINE_AA)
    if len(goals):
        cv2.polylines(img, [np.array([px(g) for g in goals], np.int32)], False, (120, 120, 255), 1, cv2.LINE_AA)
        for k, g in enumerate(goals):
            f = k / max(1, len(goals) - 1)
            cv2.circle(img, px(g), 5, (int(60 + 195 * f), 60, int(255 - 55 * f)), -1, cv2.LINE_AA)
    switch = next((k for k, p in enumerate(ep["predictions"]) if p.get("stage") == "fine"), None)
    if switch is not None and "decision_at" in ep:
        sx, sy = px(ep["trajectory"][ep["decision_at"][switch]])
        cv2.drawMarker(img, (sx, sy), (0, 255, 255), cv2.MARKER_DIAMOND, 16, 2)
    cv2.circle(img, px(traj[0]), 7, (0, 200, 0), -1, cv2.LINE_AA)
    cv2.circle(img, px(target), max(2, int(20 * m_px)), (255, 40, 40), 2, cv2.LINE_AA)
    cv2.drawMarker(img, px(target), (255, 40, 40), cv2.MARKER_STAR, 14, 2)
    cv2.drawMarker(img, px(traj[-1]), (255, 255, 255), cv2.MARKER_TILTED_CROSS, 14, 2)
    text = title or f"{ep['episode_id']}  NE {ep['ne_m']:.1f} m  {'success' if ep['success'] else 'failure'}"
    return _with_bands(img, text)


#: what each mark of the episode picture is (RGB colours as drawn)
PLOT_LEGEND = [("trajectory", (255, 220, 0)), ("predicted goals: first", (60, 60, 255)),
               ("... last", (255, 60, 200)), ("coarse -> fine", (0, 255, 255)), ("start", (0, 200, 0)),
               ("target, 20 m", (255, 40, 40)), ("end", (255, 255, 255))]


def _with_bands(img: np.ndarray, title: str) -> np.ndarray:
    """The picture with a dark title band above and a legend band below, so no text sits on the map."""
    import textwrap

    import cv2

    font, aa = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA
    w = max(img.shape[1], 520)
    lines = textwrap.wrap(title, max(20, w // 9)) or [""]
    top = np.full((12 + 20 * len(lines), w, 3), 25, np.uint8)
    for k, line in enumerate(lines):
        cv2.putText(top, line, (8, 22 + 20 * k), font, 0.55, (255, 255, 255), 1, aa)
    per_row = max(1, w // 170)
    rows = (len(PLOT_LEGEND) + per_row - 1) // per_row
    bottom = np.full((10 + 22 * rows, w, 3), 25, np.uint8)
    for k, (name, colour) in enumerate(PLOT_LEGEND):
        x, y = 10 + 170 * (k % per_row), 20 + 22 * (k // per_row)
        cv2.circle(bottom, (x + 6, y - 5), 6, colour, -1, aa)
        cv2.putText(bottom, name, (x + 18, y), font, 0.45, (235, 235, 235), 1, aa)
    body = np.full((img.shape[0], w, 3), 25, np.uint8)
    body[:, :img.shape[1]] = img
    return np.concatenate([top, body, bottom], axis=0)


def report_data_root(report: dict, data: str | None) -> str | None:
    """The data root to draw on: --data, else the report's. `hett-uav eval` on the built-in city records
    a label ("built-in synthetic city (...)"), not a path: that means the built-in city (None)."""
    if data:
        return data
    meta = report.get("meta", {})
    recorded = meta.get("data_root")
    if recorded is None or meta.get("builtin_city") or str(recorded).startswith("built-in synthetic city"):
        return None
    if not Path(recorded).exists():
        raise HettError(f"the report's data root {recorded} does not exist here; pass --data ROOT")
    return str(recorded)


def run(args) -> int:
    import cv2

    from hett_uav.citynav.cache import ensure_data
    from hett_uav.citynav.raster import load_map
    from hett_uav.io import write_bytes
    from hett_uav.policy.evaluate import load_report

    report = load_report(args.report)
    ep = pick_episode(report, args.episode, args.index)
    raster = load_map(ensure_data(report_data_root(report, args.data)), ep["map_name"])
    img = draw_episode(raster, ep, f"{report['agent']} {report['split']} {ep['episode_id']}  NE {ep['ne_m']:.1f} m")
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise HettError("PNG encoding failed")
    out = Path(args.out)
    write_bytes(out, png.tobytes())
    print(f"wrote {out} ({img.shape[1]} x {img.shape[0]} px)")
    return 0
