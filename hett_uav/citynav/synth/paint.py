"""Paint a Plan into the two CityNav rasters: the RGB orthophoto and the height raster (0.1 m cells).

Drawing is polygon filling with cv2 (sub-pixel vertices), in the order an orthophoto is built up: roads,
plots, markings, cars, cast shadows, tree canopies, roofs. Per-material grain and low-frequency tone
variation are applied at the end, in row bands to bound memory. Heights are object heights above the
ground; the caller adds the map's ground level.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from hett_uav.citynav.mapinfo import RES_M
from hett_uav.citynav.synth.plan import ASPHALT, Plan

SHIFT = 3
_SCALE = float(1 << SHIFT)
MATERIALS = ("asphalt", "sidewalk", "grass", "lawn", "garden", "lot", "path", "water", "play", "court", "pitch",
             "roof_flat", "roof_gable", "car", "tree", "shed", "mark", "hedge")
M = {name: k for k, name in enumerate(MATERIALS)}
#: per material: (grain amplitude, low-frequency amplitude), relative to the colour
TEXTURE = {"asphalt": (0.05, 0.06), "sidewalk": (0.05, 0.05), "grass": (0.09, 0.08), "lawn": (0.07, 0.06),
           "garden": (0.07, 0.06), "lot": (0.05, 0.05), "path": (0.06, 0.05), "water": (0.02, 0.06),
           "play": (0.04, 0.03), "court": (0.02, 0.02), "pitch": (0.05, 0.05), "roof_flat": (0.05, 0.04),
           "roof_gable": (0.05, 0.04), "car": (0.015, 0.0), "tree": (0.14, 0.06), "shed": (0.05, 0.03),
           "mark": (0.03, 0.03), "hedge": (0.12, 0.05)}
#: sun at azimuth 150 deg (SSE), elevation 55 deg: unit vector towards the sun, and the shadow offset per metre
SUN = np.array([0.5 * math.cos(math.radians(55)), -0.866 * math.cos(math.radians(55)), math.sin(math.radians(55))])
SHADOW_PER_M = 0.5 * np.array([-0.5, 0.866])
TREE_GREENS = ((50, 80, 40), (64, 92, 46), (42, 66, 44))


class Canvas:
    """The rasters being painted, with the world -> pixel transform of the map."""

    def __init__(self, plan: Plan, res_m: float = RES_M):
        b = plan.bounds
        self.x_min, self.y_max, self.res = b.x_min, b.y_max, res_m
        self.h, self.w = b.height_px, b.width_px
        self.rgb = np.empty((self.h, self.w, 3), np.uint8)
        self.rgb[:] = ASPHALT
        self.mat = np.zeros((self.h, self.w), np.uint8)
        self.height = np.zeros((self.h, self.w), np.float32)

    def px(self, pts) -> np.ndarray:
        """World points (N, 2) -> fixed-point pixel coords (col, row) for cv2 (SHIFT fractional bits)."""
        p = np.asarray(pts, dtype=np.float64)
        col = (p[:, 0] - self.x_min) / self.res - 0.5
        row = (self.y_max - p[:, 1]) / self.res - 0.5
        return np.round(np.stack([col, row], 1) * _SCALE).astype(np.int32)

    def pxf(self, pts) -> np.ndarray:
        p = np.asarray(pts, dtype=np.float64)
        return np.stack([(p[:, 0] - self.x_min) / self.res - 0.5, (self.y_max - p[:, 1]) / self.res - 0.5], 1)

    def fill(self, poly, colour, material: str, height_m: float | None = None):
        q = [self.px(poly)]
        cv2.fillPoly(self.rgb, q, colour, cv2.LINE_8, SHIFT)
        cv2.fillPoly(self.mat, q, M[material], cv2.LINE_8, SHIFT)
        if height_m is not None:
            cv2.fillPoly(self.height, q, float(height_m), cv2.LINE_8, SHIFT)

    def polyline(self, pts, width_m: float, colour, material: str, height_m: float = 0.0):
        q = [self.px(pts)]
        t = max(1, int(round(width_m / self.res)))
        cv2.polylines(self.rgb, q, False, colour, t, cv2.LINE_AA if t <= 2 else cv2.LINE_8, SHIFT)
        cv2.polylines(self.mat, q, False, M[material], t, cv2.LINE_8, SHIFT)
        if height_m:
            cv2.polylines(self.height, q, False, float(height_m), t, cv2.LINE_8, SHIFT)

    def crop(self, pts_world, pad_px: int = 2):
        """Integer pixel window (r0, r1, c0, c1) around world points, clipped to the raster; None if outside."""
        f = self.pxf(pts_world)
        c0, r0 = np.floor(f.min(axis=0)).astype(int) - pad_px
        c1, r1 = np.ceil(f.max(axis=0)).astype(int) + pad_px + 1
        r0, c0, r1, c1 = max(r0, 0), max(c0, 0), min(r1, self.h), min(c1, self.w)
        if r0 >= r1 or c0 >= c1:
            return None
        return r0, r1, c0, c1

    def window_xy(self, win):
        r0, r1, c0, c1 = win
        xs = self.x_min + (np.arange(c0, c1) + 0.5) * self.res
        ys = self.y_max - (np.arange(r0, r1) + 0.5) * self.res
        return np.meshgrid(xs, ys)


def _material_of(area_material: str) -> str:
    return {"shed": "shed", "water": "water"}.get(area_material, area_material)


def paint(plan: Plan, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) uint8, height above ground (H, W) float32) for a plan."""
    cv = Canvas(plan)
    for poly, material, colour, h in plan.areas:
        cv.fill(poly, colour, _material_of(material), h if h else 0.0)
    for pts, width, colour, h in plan.lines:
        material = "hedge" if h >= 1.0 and colour[1] > colour[0] else "mark" if colour[0] > 180 else "path"
        cv.polyline(pts, width, colour, material, h)
    _paint_cars(cv, plan)
    _paint_shadows(cv, plan)
    _paint_trees(cv, plan, rng)
    _paint_roofs(cv, plan, rng)
    _texture(cv, rng)
    return cv.rgb, cv.height


def _darken(cv: Canvas, pts_world: np.ndarray, factor: float = 0.62):
    """Darken the convex hull of world points (a small cast shadow) in place."""
    win = cv.crop(pts_world)
    if win is None:
        return
    r0, r1, c0, c1 = win
    m = np.zeros((r1 - r0, c1 - c0), np.uint8)
    hull = cv2.convexHull(cv.px(pts_world).reshape(-1, 1, 2)) - np.array([c0, r0]) * int(_SCALE)
    cv2.fillConvexPoly(m, hull, 1, cv2.LINE_8, SHIFT)
    sub = cv.rgb[r0:r1, c0:c1]
    sel = m.astype(bool)
    sub[sel] = (sub[sel].astype(np.float32) * factor).astype(np.uint8)


def _paint_cars(cv: Canvas, plan: Plan):
    for poly, colour, h in plan.cars:
        _darken(cv, np.concatenate([poly, poly + SHADOW_PER_M * h]), 0.6)
        q = cv.px(poly)
        cv2.fillConvexPoly(cv.rgb, q, (int(colour[0] * 0.55), int(colour[1] * 0.55), int(colour[2] * 0.55)),
                           cv2.LINE_AA, SHIFT)
        p0, p1, p2, p3 = poly
        along, across = p1 - p0, p3 - p0

        def quad(f0, f1, g0, g1, p0=p0, along=along, across=across):
            return np.array([p0 + along * f0 + across * g0, p0 + along * f1 + across * g0,
                             p0 + along * f1 + across * g1, p0 + along * f0 + across * g1])

        body = quad(0.03, 0.97, 0.06, 0.94)
        cv2.fillConvexPoly(cv.rgb, cv.px(body), colour, cv2.LINE_AA, SHIFT)
        glass = (34, 38, 44)
        front, rear = (0.62, 0.78), (0.14, 0.24)
        if h > 2.0:  # a van: long roof, short windscreen
            front, rear = (0.8, 0.88), (0.03, 0.06)
        cv2.fillConvexPoly(cv.rgb, cv.px(quad(*front, 0.12, 0.88)), glass, cv2.LINE_AA, SHIFT)
        cv2.fillConvexPoly(cv.rgb, cv.px(quad(*rear, 0.14, 0.86)), glass, cv2.LINE_AA, SHIFT)
        roof = tuple(int(min(255, c * 1.06 + 6)) for c in colour)
        cv2.fillConvexPoly(cv.rgb, cv.px(quad(rear[1], front[0], 0.16, 0.84)), roof, cv2.LINE_AA, SHIFT)
        cv2.fillConvexPoly(cv.mat, q, M["car"], cv2.LINE_8, SHIFT)
        cv2.fillConvexPoly(cv.height, q, float(h * 0.75), cv2.LINE_8, SHIFT)
        cv2.fillConvexPoly(cv.height, cv.px(quad(rear[0], front[1], 0.1, 0.9)), float(h), cv2.LINE_8, SHIFT)


def _paint_shadows(cv: Canvas, plan: Plan):
    """Darken the ground where buildings and trees cast shadows (before those are painted over it)."""
    mask = np.zeros((cv.h, cv.w), np.uint8)
    for part in plan.roofs:
        top = part.eave_m + 0.6 * part.ridge_m
        pts = np.concatenate([part.corners, part.corners + SHADOW_PER_M * top], 0)
        hull = cv2.convexHull(cv.px(pts).reshape(-1, 1, 2))
        cv2.fillConvexPoly(mask, hull, 1, cv2.LINE_8, SHIFT)
    for x, y, r, h, _ in plan.trees:
        for f in (0.35, 0.7):
            c = cv.px([(x + SHADOW_PER_M[0] * h * f, y + SHADOW_PER_M[1] * h * f)])[0]
            cv2.circle(mask, (int(c[0]), int(c[1])), int(r * 0.85 / cv.res * _SCALE), 1, -1, cv2.LINE_8, SHIFT)
    sel = mask.astype(bool)
    shaded = cv.rgb[sel].astype(np.float32) * np.array([0.58, 0.60, 0.66], np.float32)
    cv.rgb[sel] = shaded.astype(np.uint8)


def _paint_trees(cv: Canvas, plan: Plan, rng: np.random.Generator):
    for x, y, r, h, shade in plan.trees:
        k = int(rng.integers(3, 6))
        offs = rng.normal(0, 0.35 * r, (k, 2))
        rads = r * rng.uniform(0.45, 0.7, k)
        blobs = [(x, y, r)] + [(x + o[0], y + o[1], rr) for o, rr in zip(offs, rads, strict=True)]
        ext = np.array([[bx - br, by - br] for bx, by, br in blobs] + [[bx + br, by + br] for bx, by, br in blobs])
        win = cv.crop(ext)
        if win is None:
            continue
        X, Y = cv.window_xy(win)
        dome = np.full(X.shape, -1.0, np.float32)
        nx = np.zeros(X.shape, np.float32)
        ny = np.zeros(X.shape, np.float32)
        for bx, by, br in blobs:
            dx, dy = (X - bx) / br, (Y - by) / br
            d2 = dx * dx + dy * dy
            z = np.sqrt(np.clip(1.0 - d2, 0.0, None)).astype(np.float32)
            z[d2 >= 1.0] = -1.0
            better = z > dome
            dome[better] = z[better]
            nx[better], ny[better] = dx[better], dy[better]
        inside = dome >= 0
        if not inside.any():
            continue
        nz = np.maximum(dome, 0.05)
        lam = (nx * SUN[0] + ny * SUN[1] + nz * SUN[2]) / np.sqrt(nx * nx + ny * ny + nz * nz)
        base = np.array(TREE_GREENS[shade % 3], np.float32) * rng.uniform(0.9, 1.1)
        col = base[None, None, :] * (0.55 + 0.6 * np.clip(lam, 0, 1))[..., None]
        r0, r1, c0, c1 = win
        sub = cv.rgb[r0:r1, c0:c1]
        sub[inside] = np.clip(col[inside], 0, 255).astype(np.uint8)
        cv.mat[r0:r1, c0:c1][inside] = M["tree"]
        trunk = 0.4 * h
        hh = (trunk + (h - trunk) * dome).astype(np.float32)
        hsub = cv.height[r0:r1, c0:c1]
        np.maximum(hsub, np.where(inside, hh, 0.0).astype(np.float32), out=hsub)


def _paint_roofs(cv: Canvas, plan: Plan, rng: np.random.Generator):
    for part in plan.roofs:
        win = cv.crop(part.corners)
        if win is None:
            continue
        r0, r1, c0, c1 = win
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        q = cv.px(part.corners) - np.array([c0, r0]) * int(_SCALE)
        cv2.fillConvexPoly(mask, q, 1, cv2.LINE_8, SHIFT)
        inside = mask.astype(bool)
        if not inside.any():
            continue
        colour = np.array(part.colour, np.float32)
        sub = cv.rgb[r0:r1, c0:c1]
        hsub = cv.height[r0:r1, c0:c1]
        if part.roof_type in ("gable", "hip"):
            X, Y = cv.window_xy(win)
            centre = part.corners.mean(axis=0)
            n = np.array([-part.ridge_dir[1], part.ridge_dir[0]])
            t = (X - centre[0]) * n[0] + (Y - centre[1]) * n[1]
            s = (X - centre[0]) * part.ridge_dir[0] + (Y - centre[1]) * part.ridge_dir[1]
            hw = 0.5 * max(abs(float(np.dot(part.corners[1] - part.corners[0], n))),
                           abs(float(np.dot(part.corners[3] - part.corners[0], n))))
            hw = max(hw, 0.5)
            slope = part.ridge_m / hw
            norm = np.sqrt(1 + slope * slope)
            side_t = hw - np.abs(t)
            face_n = np.sign(t)[..., None] * n  # (h, w, 2): the outward horizontal normal of the roof face
            if part.roof_type == "hip":
                hl = 0.5 * max(abs(float(np.dot(part.corners[1] - part.corners[0], part.ridge_dir))),
                               abs(float(np.dot(part.corners[3] - part.corners[0], part.ridge_dir))))
                side_s = hl - np.abs(s)
                end = side_s < side_t
                face_n = np.where(end[..., None], np.sign(s)[..., None] * part.ridge_dir, face_n)
                side_t = np.minimum(side_t, side_s)
            lam = (slope * (face_n[..., 0] * SUN[0] + face_n[..., 1] * SUN[1]) + SUN[2]) / norm
            shade = 0.5 + 0.68 * lam
            shade = shade * (0.97 + 0.03 * np.sin(2 * np.pi * t / 0.35)) * (0.985 + 0.015 * np.sin(2 * np.pi * s / 0.9))
            shade = np.where(np.abs(t) < 0.18, shade * 0.8, shade)
            shade = np.where(side_t < 0.25, shade * 0.85, shade)
            col = colour[None, None, :] * shade[..., None]
            sub[inside] = np.clip(col[inside], 0, 255).astype(np.uint8)
            hh = part.eave_m + part.ridge_m * np.clip(side_t / hw, 0.0, 1.0)
            hsub[inside] = hh[inside].astype(np.float32)
            cv.mat[r0:r1, c0:c1][inside] = M["roof_gable"]
        else:
            sub[inside] = colour.astype(np.uint8)
            edge = np.zeros_like(mask)
            cv2.polylines(edge, [q], True, 1, max(2, int(0.5 / cv.res)), cv2.LINE_8, SHIFT)
            rim = edge.astype(bool) & inside
            sub[rim] = np.clip(colour * 0.78, 0, 255).astype(np.uint8)
            hsub[inside] = np.float32(part.eave_m)
            hsub[rim] = np.float32(part.eave_m + 0.6)
            cv.mat[r0:r1, c0:c1][inside] = M["roof_flat"]
    for corners, h, colour in plan.rooftop_units:
        q = cv.px(corners)
        _darken(cv, np.concatenate([corners, corners + SHADOW_PER_M * 1.5]))
        cv2.fillConvexPoly(cv.rgb, q, colour, cv2.LINE_AA, SHIFT)
        cv2.fillConvexPoly(cv.height, q, float(h), cv2.LINE_8, SHIFT)


def _texture(cv: Canvas, rng: np.random.Generator, band_rows: int = 512):
    """Multiply each pixel by 1 + grain * g[material] + low-frequency tone * l[material]."""
    amp_g = np.array([TEXTURE[m][0] for m in MATERIALS], np.float32)
    amp_l = np.array([TEXTURE[m][1] for m in MATERIALS], np.float32)
    tile = rng.standard_normal((509, 521)).astype(np.float32)
    low_src = rng.standard_normal((cv.h // 48 + 3, cv.w // 48 + 3)).astype(np.float32)
    low = cv2.resize(low_src, (cv.w + 96, cv.h + 96), interpolation=cv2.INTER_CUBIC)[48:48 + cv.h, 48:48 + cv.w]
    low2_src = rng.standard_normal((cv.h // 8 + 3, cv.w // 8 + 3)).astype(np.float32)
    for r0 in range(0, cv.h, band_rows):
        r1 = min(cv.h, r0 + band_rows)
        rows = np.arange(r0, r1) % tile.shape[0]
        cols = np.arange(cv.w) % tile.shape[1]
        grain = tile[rows][:, cols]
        mat = cv.mat[r0:r1]
        mid = cv2.resize(low2_src[r0 // 8: r1 // 8 + 3], (cv.w // 8 * 8 + 24, (r1 // 8 + 3 - r0 // 8) * 8),
                         interpolation=cv2.INTER_LINEAR)[r0 % 8: r0 % 8 + (r1 - r0), : cv.w]
        f = 1.0 + amp_g[mat] * grain + amp_l[mat] * (0.7 * low[r0:r1] + 0.3 * mid)
        band = cv.rgb[r0:r1].astype(np.float32) * f[..., None]
        cv.rgb[r0:r1] = np.clip(band, 0, 255).astype(np.uint8)
