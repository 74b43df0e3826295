"""The vector plan of one synthetic city block: streets, plots, buildings, parking lots, cars, grounds, trees.

The street grid is laid out in a local frame (u, v) whose axes are the grid's, then rotated by the map's
street angle about the map centre into xy_map; every generator below works in that local frame with
axis-aligned rectangles `(u0, v0, u1, v1)`, and `Plan` turns them into world polygons as they are added.
Everything is drawn from one numpy Generator, so a plan is a pure function of (map bounds, seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

from hett_uav.citynav.mapinfo import MapBounds
from hett_uav.citynav.synth.names import NamePool

Rect = tuple[float, float, float, float]

ROOF_COLOURS = {
    "red": (152, 74, 58), "brown": (118, 84, 64), "dark grey": (70, 70, 73), "grey": (132, 133, 136),
    "white": (212, 212, 206), "light grey": (172, 172, 168), "black": (44, 45, 48), "green": (96, 128, 112),
}
PITCHED_ROOF_P = {"red": 0.42, "brown": 0.23, "dark grey": 0.25, "grey": 0.10}
FLAT_ROOF_P = {"grey": 0.34, "light grey": 0.22, "white": 0.16, "dark grey": 0.16, "black": 0.08, "green": 0.04}
CAR_COLOURS = {
    "white": (232, 232, 228), "black": (26, 26, 30), "silver": (186, 189, 193), "grey": (108, 110, 115),
    "red": (168, 32, 30), "blue": (36, 66, 150), "dark blue": (28, 36, 78), "green": (44, 92, 52),
    "yellow": (222, 190, 42), "beige": (198, 184, 150),
}
CAR_COLOUR_P = {"white": 0.21, "black": 0.17, "silver": 0.15, "grey": 0.14, "red": 0.09, "blue": 0.10,
                "dark blue": 0.05, "green": 0.03, "yellow": 0.02, "beige": 0.04}
#: vehicle kind -> (length_m, width_m, height_m)
VEHICLES = {"hatchback": (4.0, 1.75, 1.48), "car": (4.6, 1.85, 1.46), "SUV": (4.8, 1.95, 1.75),
            "van": (5.3, 2.0, 2.1)}
VEHICLE_P = {"hatchback": 0.32, "car": 0.42, "SUV": 0.18, "van": 0.08}

STALL_W_M = 2.6
STALL_D_M = 5.0
LANE_W_M = 6.5


def _pick(rng: np.random.Generator, probs: dict[str, float]) -> str:
    keys = list(probs)
    p = np.array([probs[k] for k in keys], dtype=np.float64)
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


@dataclass(eq=False)
class Item:
    """One object of objects.json: type, world footprint polygon (open ring), height above ground, attributes."""

    kind: str
    poly: np.ndarray
    height_m: float
    name: str = ""
    attrs: dict = field(default_factory=dict)

    @property
    def centre(self) -> tuple[float, float]:
        c = self.poly.mean(axis=0)
        return float(c[0]), float(c[1])


@dataclass
class RoofPart:
    """One rectangle of a building's roof in world coordinates (for painting)."""

    corners: np.ndarray  # (4, 2) world
    ridge_dir: np.ndarray  # unit vector along the ridge (world)
    roof_type: str  # "flat", "gable" or "hip"
    eave_m: float
    ridge_m: float
    colour: tuple[int, int, int]


@dataclass
class Plan:
    """Everything painted on one map, in xy_map, plus the objects of objects.json."""

    bounds: MapBounds
    theta_rad: float
    centre: tuple[float, float]
    items: list[Item] = field(default_factory=list)
    areas: list[tuple[np.ndarray, str, tuple[int, int, int], float]] = field(default_factory=list)
    lines: list[tuple[np.ndarray, float, tuple[int, int, int], float]] = field(default_factory=list)
    roofs: list[RoofPart] = field(default_factory=list)
    rooftop_units: list[tuple[np.ndarray, float, tuple[int, int, int]]] = field(default_factory=list)
    cars: list[tuple[np.ndarray, tuple[int, int, int], float]] = field(default_factory=list)
    trees: list[tuple[float, float, float, float, int]] = field(default_factory=list)
    lots: list[dict] = field(default_factory=list)
    blocks: list[dict] = field(default_factory=list)
    road_area_polys: list[np.ndarray] = field(default_factory=list)

    # -- local (u, v) -> world --------------------------------------------------------------------
    def w(self, pts) -> np.ndarray:
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        return np.stack([self.centre[0] + c * p[:, 0] - s * p[:, 1], self.centre[1] + s * p[:, 0] + c * p[:, 1]], 1)

    def wdir(self, d) -> np.ndarray:
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])

    def rect_w(self, r: Rect) -> np.ndarray:
        u0, v0, u1, v1 = r
        return self.w([(u0, v0), (u1, v0), (u1, v1), (u0, v1)])

    def inside_map(self, xy, margin_m: float = 0.0) -> bool:
        b = self.bounds
        return b.x_min + margin_m <= xy[0] <= b.x_max - margin_m and b.y_min + margin_m <= xy[1] <= b.y_max - margin_m

    # -- adding things ----------------------------------------------------------------------------
    def area(self, r_or_poly, material: str, colour, height_m: float = 0.0, local: bool = True):
        poly = self.rect_w(r_or_poly) if (local and len(r_or_poly) == 4 and np.ndim(r_or_poly) == 1) else (
            self.w(r_or_poly) if local else np.asarray(r_or_poly, dtype=np.float64))
        self.areas.append((poly, material, tuple(int(c) for c in colour), float(height_m)))
        return poly

    def line(self, pts_local, width_m: float, colour, height_m: float = 0.0):
        self.lines.append((self.w(pts_local), float(width_m), tuple(int(c) for c in colour), float(height_m)))

    def tree(self, u: float, v: float, radius_m: float, height_m: float, shade: int):
        x, y = self.w([(u, v)])[0]
        self.trees.append((float(x), float(y), float(radius_m), float(height_m), int(shade)))

    def building(self, rects: list[Rect], roof_type: str, roof_colour: str, eave_m: float, ridge_m: float,
                 ridge_axis: str, name: str = "", units: int = 0, rng: np.random.Generator | None = None,
                 **attrs) -> Item | None:
        """Add a building made of axis-aligned local rectangles; returns its Item (None if off the map)."""
        geom = unary_union([box(*r) for r in rects])
        if geom.geom_type != "Polygon":
            geom = geom.convex_hull
        ring = np.asarray(geom.exterior.coords)[:-1]
        poly = self.w(ring)
        c = poly.mean(axis=0)
        if not self.inside_map(c, 2.0):
            return None
        base = np.array(ROOF_COLOURS[roof_colour], dtype=np.float64)
        rng = rng or np.random.default_rng(0)
        tint = np.clip(base * rng.uniform(0.9, 1.1) + rng.normal(0, 2, 3), 0, 255)
        colour = tuple(int(v) for v in tint)
        houses = int(attrs.get("houses", 1))
        for r in rects:
            axis = ridge_axis
            if roof_type == "gable" and len(rects) > 1:
                axis = "u" if (r[2] - r[0]) >= (r[3] - r[1]) else "v"
            d = self.wdir((1.0, 0.0) if axis == "u" else (0.0, 1.0))
            ridge = ridge_m if roof_type != "flat" else 0.0
            if roof_type == "gable" and houses > 1 and len(rects) == 1:
                # one roof per house of a terrace: a slightly different tint each, a chimney on each party wall
                a0, a1 = (r[0], r[2]) if axis == "u" else (r[1], r[3])
                step = (a1 - a0) / houses
                mid = 0.5 * (r[1] + r[3]) if axis == "u" else 0.5 * (r[0] + r[2])
                for hsub in range(houses):
                    b0, b1 = a0 + hsub * step, a0 + (hsub + 1) * step
                    sub = (b0, r[1], b1, r[3]) if axis == "u" else (r[0], b0, r[2], b1)
                    tint_h = tuple(int(min(255, max(0, c * rng.uniform(0.94, 1.06)))) for c in colour)
                    self.roofs.append(RoofPart(self.rect_w(sub), d, roof_type, eave_m, ridge, tint_h))
                    if hsub and rng.random() < 0.8:
                        ch = (b0 - 0.35, mid - 0.7, b0 + 0.35, mid + 0.7) if axis == "u" else (mid - 0.7, b0 - 0.35,
                                                                                               mid + 0.7, b0 + 0.35)
                        self.rooftop_units.append((self.rect_w(ch), eave_m + ridge + 0.9, (128, 74, 60)))
            else:
                self.roofs.append(RoofPart(self.rect_w(r), d, roof_type, eave_m, ridge, colour))
        if roof_type == "flat" and units and rng is not None:
            r = max(rects, key=lambda q: (q[2] - q[0]) * (q[3] - q[1]))
            for _ in range(units):
                du, dv = rng.uniform(1.2, 4.0), rng.uniform(1.2, 3.0)
                if r[2] - r[0] < du + 4 or r[3] - r[1] < dv + 4:
                    continue
                uu = rng.uniform(r[0] + 2, r[2] - 2 - du)
                vv = rng.uniform(r[1] + 2, r[3] - 2 - dv)
                grey = int(rng.integers(170, 215))
                self.rooftop_units.append((self.rect_w((uu, vv, uu + du, vv + dv)), eave_m + rng.uniform(1.0, 2.5),
                                           (grey, grey, grey + 3)))
        u0, v0, u1, v1 = geom.bounds
        height = eave_m + (ridge_m if roof_type != "flat" else 0.0)
        dims = [u1 - u0, v1 - v0]
        shape = {1: "rectangular", 2: "L-shaped", 3: "U-shaped"}.get(len(rects), "cross-shaped")
        if attrs.get("shape"):
            shape = attrs.pop("shape")
        item = Item("Building", poly, height, name, dict(
            roof_colour=roof_colour, roof_type="flat" if roof_type == "flat" else "pitched", shape=shape,
            footprint_m2=float(geom.area), length_m=float(max(dims)), width_m=float(min(dims)), **attrs))
        self.items.append(item)
        return item

    def car(self, u: float, v: float, along_u: bool, rng: np.random.Generator, **attrs) -> Item | None:
        vtype = _pick(rng, VEHICLE_P)
        colour = "white" if vtype == "van" and rng.random() < 0.6 else _pick(rng, CAR_COLOUR_P)
        length, width, height = VEHICLES[vtype]
        length *= rng.uniform(0.95, 1.05)
        hl, hw = length / 2, width / 2
        ang = rng.normal(0.0, 0.04)
        ca, sa = math.cos(ang), math.sin(ang)
        loc = np.array([(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)])
        if not along_u:
            loc = loc[:, ::-1] * np.array([1.0, 1.0])
        rot = np.stack([ca * loc[:, 0] - sa * loc[:, 1], sa * loc[:, 0] + ca * loc[:, 1]], 1)
        poly = self.w(rot + np.array([u, v]))
        if not self.inside_map(poly.mean(axis=0), 1.0):
            return None
        rgb = np.clip(np.array(CAR_COLOURS[colour], dtype=np.float64) + rng.normal(0, 5, 3), 0, 255)
        self.cars.append((poly, tuple(int(c) for c in rgb), height))
        item = Item("Car", poly, height, "", dict(colour=colour, vtype=vtype, length_m=length, **attrs))
        self.items.append(item)
        return item


# -- the street grid -----------------------------------------------------------------------------------

def _grid_lines(rng, lo, hi):
    """Road centre positions and widths along one axis, covering [lo, hi]."""
    pos, widths = [], []
    x = lo + rng.uniform(-10.0, 40.0)
    while x < hi + 60.0:
        pos.append(x)
        widths.append(rng.uniform(13.0, 16.0) if rng.random() < 0.3 else rng.uniform(8.5, 10.5))
        x += rng.uniform(62.0, 118.0)
    return pos, widths


ASPHALT = (92, 93, 96)
SIDEWALK = (164, 162, 158)
KERB = (190, 188, 184)
GRASS = (92, 122, 62)
LAWN = (104, 136, 70)
MARK_WHITE = (228, 228, 222)
MARK_YELLOW = (214, 180, 60)
LOT_ASPHALT = (78, 79, 82)
PATH = (172, 166, 150)


def make_plan(bounds: MapBounds, rng: np.random.Generator) -> Plan:
    """Lay out one map: a rotated street grid, then one land use per block."""
    theta = 0.0 if rng.random() < 0.25 else float(rng.uniform(-0.38, 0.38))
    plan = Plan(bounds, theta, bounds.centre_xy)
    names = NamePool(rng)
    half = 0.5 * math.hypot(bounds.x_max - bounds.x_min, bounds.y_max - bounds.y_min) + 10.0
    ups, uws = _grid_lines(rng, -half, half)
    vps, vws = _grid_lines(rng, -half, half)
    # cells between consecutive road lines; merge some horizontal / vertical neighbour pairs
    nu, nv = len(ups) - 1, len(vps) - 1
    cells = {}
    for i in range(nu):
        for j in range(nv):
            cells[(i, j)] = (ups[i] + uws[i] / 2, vps[j] + vws[j] / 2, ups[i + 1] - uws[i + 1] / 2,
                             vps[j + 1] - vws[j + 1] / 2)
    used, blocks = set(), []
    removed_u, removed_v = set(), set()  # road segments removed: (line i, cell row j) / (line j, cell col i)
    order = sorted(cells)
    for key in order:
        if key in used:
            continue
        i, j = key
        r = cells[key]
        roll = rng.random()
        if roll < 0.12 and (i + 1, j) in cells and (i + 1, j) not in used and 0 < i + 1 < nu:
            r2 = cells[(i + 1, j)]
            r = (r[0], max(r[1], r2[1]), r2[2], min(r[3], r2[3]))
            used.add((i + 1, j))
            removed_u.add((i + 1, j))
        elif roll < 0.24 and (i, j + 1) in cells and (i, j + 1) not in used:
            r2 = cells[(i, j + 1)]
            r = (max(r[0], r2[0]), r[1], min(r[2], r2[2]), r2[3])
            used.add((i, j + 1))
            removed_v.add((j + 1, i))
        used.add(key)
        blocks.append(r)
    _road_marks(plan, ups, uws, vps, vws, removed_u, removed_v, half)
    # keep blocks that touch the map; land use per block
    visible = []
    for r in blocks:
        poly = plan.rect_w(r)
        bx0, by0 = poly.min(axis=0)
        bx1, by1 = poly.max(axis=0)
        if bx1 < bounds.x_min or bx0 > bounds.x_max or by1 < bounds.y_min or by0 > bounds.y_max:
            continue
        visible.append(r)
    uses = _assign_uses(rng, plan, visible)
    for bid, (r, use) in enumerate(zip(visible, uses, strict=True)):
        sw = rng.uniform(2.2, 3.6)
        plan.area(r, "sidewalk", SIDEWALK)
        inner = (r[0] + sw, r[1] + sw, r[2] - sw, r[3] - sw)
        plan.line([(inner[0], inner[1]), (inner[2], inner[1]), (inner[2], inner[3]), (inner[0], inner[3]),
                   (inner[0], inner[1])], 0.3, KERB)
        info = {"id": bid, "use": use, "rect_local": r, "poly": plan.rect_w(r), "street": names.street()}
        plan.blocks.append(info)
        n0 = len(plan.items)
        BLOCK_USES[use](plan, rng, names, inner, info)
        _street_edge(plan, rng, r, sw, use, info)
        for it in plan.items[n0:]:
            it.attrs.setdefault("block", bid)
            it.attrs.setdefault("street", info["street"])
    return plan


def _road_marks(plan, ups, uws, vps, vws, removed_u, removed_v, half):
    """Centre dashes, edge lines on main roads and zebra crossings, segment by segment between junctions."""
    for axis, (lines_p, lines_w, cross_p, cross_w, removed) in enumerate(
            ((ups, uws, vps, vws, removed_u), (vps, vws, ups, uws, removed_v))):
        for i, (p, wd) in enumerate(zip(lines_p, lines_w, strict=True)):
            for j in range(len(cross_p) - 1):
                if (i, j) in removed:
                    continue
                a0 = cross_p[j] + cross_w[j] / 2 + 1.0
                a1 = cross_p[j + 1] - cross_w[j + 1] / 2 - 1.0
                if a1 - a0 < 8:
                    continue
                def seg(off, s0, s1, p=p, axis=axis):
                    return [(p + off, s0), (p + off, s1)] if axis == 0 else [(s0, p + off), (s1, p + off)]
                main = wd > 12.0
                dash, gap = (3.0, 6.0) if not main else (4.0, 5.0)
                s = a0 + 4.0
                while s + dash < a1 - 4.0:
                    plan.line(seg(0.0, s, s + dash), 0.15, MARK_WHITE)
                    s += dash + gap
                if main:
                    for off in (-wd / 2 + 0.8, wd / 2 - 0.8):
                        plan.line(seg(off, a0, a1), 0.12, MARK_WHITE)
                    for s_end, sgn in ((a0 + 1.5, 1.0), (a1 - 1.5, -1.0)):
                        for k in range(int((wd - 1.0) / 1.0)):
                            off = -wd / 2 + 0.9 + k * 1.0
                            plan.line(seg(off + 0.25, s_end, s_end + sgn * 3.0), 0.5, MARK_WHITE)


def _assign_uses(rng, plan, rects):
    """One land use per block; the blocks most inside the map get the uses the language needs (shops with car
    parks, a public car park, a park, a church or hall) so that every map has landmarks and parked cars."""
    weights = {"residential": 0.5, "commercial": 0.09, "park": 0.06, "sports": 0.04, "institution": 0.11,
               "offices": 0.16, "parking": 0.04}
    uses = [_pick(rng, weights) for _ in rects]
    b = plan.bounds
    frame = box(b.x_min, b.y_min, b.x_max, b.y_max)
    inside = [Polygon(plan.rect_w(r)).intersection(frame).area / max(Polygon(plan.rect_w(r)).area, 1e-6)
              for r in rects]
    order = sorted(range(len(rects)), key=lambda k: (-round(inside[k], 2), float(rng.random())))
    need = ["commercial", "institution", "parking", "park"] + (["sports"] if len(rects) > 12 else [])
    for use, k in zip(need, order, strict=False):  # the first len(need) rects of `order`
        uses[k] = use
    return uses


def _street_edge(plan, rng, r, sw, use, info):
    """Street trees in the sidewalk and cars parked along the kerb, side by side of the block."""
    u0, v0, u1, v1 = r
    sides = [((u0, v0), (1, 0), (0, 1), u1 - u0), ((u1, v1), (-1, 0), (0, -1), u1 - u0),
             ((u1, v0), (0, 1), (-1, 0), v1 - v0), ((u0, v1), (0, -1), (1, 0), v1 - v0)]
    park_p = {"residential": 0.5, "commercial": 0.25, "offices": 0.35, "institution": 0.3}.get(use, 0.12)
    for (ou, ov), (au, av), (nu_, nv_), length in sides:
        if rng.random() < 0.55:
            step = rng.uniform(11.0, 18.0)
            s = rng.uniform(4.0, 9.0)
            while s < length - 4.0:
                t = sw * 0.5
                plan.tree(ou + au * s + nu_ * t, ov + av * s + nv_ * t, rng.uniform(2.2, 3.6), rng.uniform(7, 12),
                          int(rng.integers(3)))
                s += step * rng.uniform(0.8, 1.2)
        if rng.random() < park_p:
            s = rng.uniform(8.0, 14.0)
            while s < length - 10.0:
                if rng.random() < 0.55:
                    t = -1.25
                    plan.car(ou + au * s + nu_ * t, ov + av * s + nv_ * t, au != 0, rng, place="street",
                             block=info["id"])
                s += rng.uniform(5.6, 7.0)


# -- land uses ---------------------------------------------------------------------------------------

def _sub(r: Rect, side: str, depth: float) -> tuple[Rect, Rect]:
    """Split r into (strip of `depth` on `side`, remainder); side in 'u0', 'u1', 'v0', 'v1'."""
    u0, v0, u1, v1 = r
    if side == "u0":
        return (u0, v0, u0 + depth, v1), (u0 + depth, v0, u1, v1)
    if side == "u1":
        return (u1 - depth, v0, u1, v1), (u0, v0, u1 - depth, v1)
    if side == "v0":
        return (u0, v0, u1, v0 + depth), (u0, v0 + depth, u1, v1)
    return (u0, v1 - depth, u1, v1), (u0, v0, u1, v1 - depth)


def _trees_in(plan, rng, r: Rect, n: int, rmin=2.0, rmax=5.5, avoid: tuple[Rect, ...] = ()):
    """n trees at random in r, none whose canopy reaches into an `avoid` rectangle (car parks, buildings)."""
    u0, v0, u1, v1 = r
    if u1 - u0 < 2 or v1 - v0 < 2:
        return
    for _ in range(n):
        rad = rng.uniform(rmin, rmax)
        tu, tv = rng.uniform(u0 + 1, u1 - 1), rng.uniform(v0 + 1, v1 - 1)
        if any(q[0] - rad < tu < q[2] + rad and q[1] - rad < tv < q[3] + rad for q in avoid):
            continue
        plan.tree(tu, tv, rad, rng.uniform(5.0, 9.0) + rad, int(rng.integers(3)))


def _jitter(rng, colour, amount=8.0):
    """A colour varied mostly in brightness (a per-channel shift would tint greys pink or blue)."""
    c = np.array(colour, dtype=np.float64)
    c = c * (1.0 + rng.normal(0, amount / 120.0)) + rng.normal(0, amount / 4.0, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def residential(plan: Plan, rng, names: NamePool, r: Rect, info: dict):
    """Terraces and semis along the two long sides, back gardens with fences, sheds and trees between."""
    u0, v0, u1, v1 = r
    plan.area(r, "garden", _jitter(rng, GRASS, 6))
    long_u = (u1 - u0) >= (v1 - v0)
    depth_total = (v1 - v0) if long_u else (u1 - u0)
    sides = ("v0", "v1") if long_u else ("u0", "u1")
    row_depth = depth_total / 2
    named = 0
    for side in sides:
        strip, _ = _sub(r, side, row_depth)
        su0, sv0, su1, sv1 = strip
        length = (su1 - su0) if long_u else (sv1 - sv0)
        setback = rng.uniform(2.5, 6.0)
        house_d = rng.uniform(8.0, 10.5)
        s = rng.uniform(1.0, 4.0)
        roof = _pick(rng, PITCHED_ROOF_P)
        while s < length - 8.0:
            n_houses = int(rng.choice([1, 2, 2, 3, 4, 5, 6]))
            house_w = rng.uniform(5.0, 7.5) if n_houses > 1 else rng.uniform(8.0, 11.0)
            run = min(n_houses * house_w, length - s - 1.0)
            if run < 6.0:
                break
            if rng.random() < 0.3:
                roof = _pick(rng, PITCHED_ROOF_P)
            t0 = setback if side in ("v0", "u0") else row_depth - setback - house_d
            if long_u:
                rect = (su0 + s, sv0 + t0, su0 + s + run, sv0 + t0 + house_d)
                garden = (rect[0], sv0 + t0 + house_d if side == "v0" else sv0, rect[2],
                          sv1 if side == "v0" else sv0 + t0)
            else:
                rect = (su0 + t0, sv0 + s, su0 + t0 + house_d, sv0 + s + run)
                garden = (su0 + t0 + house_d if side == "u0" else su0, rect[1], su1 if side == "u0" else su0 + t0,
                          rect[3])
            rects = [rect]
            if n_houses == 1 and rng.random() < 0.4:  # an L-shaped detached house
                ext = rng.uniform(3.0, 5.0)
                if long_u:
                    rects.append((rect[0], rect[3] if side == "v0" else rect[1] - ext, rect[0] + 4.5,
                                  rect[3] + ext if side == "v0" else rect[1]))
                else:
                    rects.append((rect[2] if side == "u0" else rect[0] - ext, rect[1], rect[2] + ext
                                  if side == "u0" else rect[0], rect[1] + 4.5))
            name, cat = "", "house" if n_houses <= 2 else "terrace"
            corner = s < 5.0 or s + run > length - 9.0
            if corner and named < 2 and rng.random() < 0.45:
                kind = rng.random()
                name, cat = (names.pub(), "pub") if kind < 0.5 else (names.shop(), "shop") if kind < 0.8 else (
                    names.civic(), "civic")
                named += 1
            eave = rng.uniform(5.8, 7.4)
            ridge = rng.uniform(2.4, 3.6)
            axis = "u" if long_u else "v"
            if n_houses > 1 and not name:
                # one building per house, as OpenStreetMap maps terraces and semis; chimneys on party walls
                cat = "terraced house" if n_houses >= 3 else "semi-detached house"
                a0, a1 = (rect[0], rect[2]) if long_u else (rect[1], rect[3])
                step = (a1 - a0) / n_houses
                mid = 0.5 * (rect[1] + rect[3]) if long_u else 0.5 * (rect[0] + rect[2])
                for h_i in range(n_houses):
                    b0, b1 = a0 + h_i * step, a0 + (h_i + 1) * step
                    sub = (b0, rect[1], b1, rect[3]) if long_u else (rect[0], b0, rect[2], b1)
                    plan.building([sub], "gable", roof, eave, ridge, axis, rng=rng, category=cat, houses=1,
                                  position=h_i + 1, row_houses=n_houses)
                    if h_i and rng.random() < 0.8:
                        ch = (b0 - 0.35, mid - 0.7, b0 + 0.35, mid + 0.7) if long_u else (mid - 0.7, b0 - 0.35,
                                                                                             mid + 0.7, b0 + 0.35)
                        plan.rooftop_units.append((plan.rect_w(ch), eave + ridge + 0.9, (128, 74, 60)))
            else:
                kind = "hip" if n_houses <= 2 and len(rects) == 1 and rng.random() < 0.5 else "gable"
                plan.building(rects, kind, roof, eave, ridge, axis, name=name, rng=rng, category=cat,
                              houses=n_houses)
            # gardens: fences between plots, lawn / patio tones, sheds and trees
            gu0, gv0, gu1, gv1 = garden
            for k in range(n_houses):
                if long_u:
                    plot = (gu0 + k * house_w, gv0, min(gu0 + (k + 1) * house_w, gu1), gv1)
                    fence = [(plot[2], gv0), (plot[2], gv1)]
                else:
                    plot = (gu0, gv0 + k * house_w, gu1, min(gv0 + (k + 1) * house_w, gv1))
                    fence = [(gu0, plot[3]), (gu1, plot[3])]
                if plot[2] - plot[0] < 1 or plot[3] - plot[1] < 1:
                    continue
                tone = _jitter(rng, (LAWN if rng.random() < 0.85 else (120, 112, 90)), 5)
                plan.area(plot, "garden", tone)
                plan.line(fence, 0.25, (118, 100, 78), 1.6)
                if rng.random() < 0.3:
                    su = rng.uniform(plot[0], max(plot[0], plot[2] - 3))
                    sv = rng.uniform(plot[1], max(plot[1], plot[3] - 3))
                    plan.area((su, sv, su + 2.4, sv + 2.0), "shed", _jitter(rng, (120, 110, 96), 12), 2.3)
                if rng.random() < 0.35:
                    _trees_in(plan, rng, plot, 1, 1.8, 3.5)
            # front garden hedge
            if long_u:
                hv = sv0 + 0.6 if side == "v0" else sv1 - 0.6
                plan.line([(rect[0], hv), (rect[2], hv)], 0.8, (58, 88, 44), 1.2)
            else:
                hu = su0 + 0.6 if side == "u0" else su1 - 0.6
                plan.line([(hu, rect[1]), (hu, rect[3])], 0.8, (58, 88, 44), 1.2)
            s += run + rng.uniform(1.5, 5.0)


def parking_lot(plan: Plan, rng, r: Rect, name: str, owner: str | None, info: dict, occupancy: float | None = None,
                max_long_m: float = 64.0, max_short_m: float = 44.0):
    """A lot of stall rows ("aisles") with white stall lines and parked cars; records aisles for the language."""
    u0, v0, u1, v1 = r
    if u1 - u0 < 14 or v1 - v0 < 14:
        return None
    lu, lv = min(u1 - u0, max_long_m), min(v1 - v0, max_long_m)
    if lu >= lv:
        lv = min(lv, max_short_m)
    else:
        lu = min(lu, max_short_m)
    cu, cv = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
    r = u0, v0, u1, v1 = (cu - lu / 2, cv - lv / 2, cu + lu / 2, cv + lv / 2)
    plan.area(r, "lot", _jitter(rng, LOT_ASPHALT, 4))
    rows_along_u = (u1 - u0) >= (v1 - v0)
    cross0, cross1 = (v0, v1) if rows_along_u else (u0, u1)
    along0, along1 = (u0 + 2.0, u1 - 2.0) if rows_along_u else (v0 + 2.0, v1 - 2.0)
    occupancy = float(rng.uniform(0.45, 0.85)) if occupancy is None else occupancy
    lot_id = len(plan.lots)
    rows = []
    t = cross0 + 0.8
    pattern = ("row", "lane", "row")  # back-to-back stall rows share no lane: row lane row row lane row ...
    k = 0
    while True:
        kind = pattern[k % 3]
        size = STALL_D_M if kind == "row" else LANE_W_M
        if t + size > cross1 - 0.8:
            break
        if kind == "row":
            rows.append((t, t + size))
        t += size
        k += 1
    if not rows:
        return None
    lot_poly = plan.rect_w(r)
    item = Item("Parking", lot_poly, 0.0, name, dict(category="parking", owner=owner or "", lot=lot_id,
                                                    n_aisles=len(rows)))
    if not plan.inside_map(item.centre, 2.0):
        return None
    plan.items.append(item)
    aisles = []
    n_stalls = int((along1 - along0) / STALL_W_M)
    for c0, c1 in rows:
        cars = []
        for sidx in range(n_stalls + 1):
            s = along0 + sidx * STALL_W_M
            line = [(s, c0), (s, c1)] if rows_along_u else [(c0, s), (c1, s)]
            plan.line(line, 0.12, MARK_WHITE)
        for sidx in range(n_stalls):
            if rng.random() > occupancy:
                continue
            s = along0 + (sidx + 0.5) * STALL_W_M + rng.normal(0, 0.12)
            c = 0.5 * (c0 + c1) + rng.normal(0, 0.2)
            uv = (s, c) if rows_along_u else (c, s)
            car = plan.car(uv[0], uv[1], not rows_along_u, rng, place="lot", lot=lot_id, block=info["id"])
            if car is not None:
                cars.append(car)
        aisles.append(cars)
    plan.lots.append({"id": lot_id, "item": item, "aisles": aisles, "name": name, "owner": owner or "",
                      "along_dir": plan.wdir((1, 0) if rows_along_u else (0, 1))})
    return item


def commercial(plan: Plan, rng, names: NamePool, r: Rect, info: dict):
    """A shop (flat roof, named) along one side, its car park on the rest, a planted border."""
    u0, v0, u1, v1 = r
    plan.area(r, "lawn", _jitter(rng, LAWN, 8))
    long_u = (u1 - u0) >= (v1 - v0)
    side = ("v0" if rng.random() < 0.5 else "v1") if long_u else ("u0" if rng.random() < 0.5 else "u1")
    depth = ((v1 - v0) if long_u else (u1 - u0)) * rng.uniform(0.32, 0.5)
    strip, rest = _sub(r, side, depth)
    shop = names.shop()
    su0, sv0, su1, sv1 = strip
    margin = 3.0
    frac = rng.uniform(0.45, 0.8)
    if long_u:
        L = (su1 - su0 - 2 * margin) * frac
        off = rng.uniform(margin, su1 - su0 - margin - L)
        rect = (su0 + off, sv0 + margin, su0 + off + L, sv1 - margin)
    else:
        L = (sv1 - sv0 - 2 * margin) * frac
        off = rng.uniform(margin, sv1 - sv0 - margin - L)
        rect = (su0 + margin, sv0 + off, su1 - margin, sv0 + off + L)
    plan.building([rect], "flat", _pick(rng, FLAT_ROOF_P), rng.uniform(8.0, 13.0), 0.0, "u", name=shop,
                  units=int(rng.integers(2, 7)), rng=rng, category="shop")
    lot_r = (rest[0] + 3.0, rest[1] + 3.0, rest[2] - 3.0, rest[3] - 3.0)
    lot_name = names.car_park(shop) if rng.random() < 0.6 else ""
    parking_lot(plan, rng, lot_r, lot_name, shop, info)
    ru0, rv0, ru1, rv1 = rest
    for edge in ((ru0, rv0, ru1, rv0 + 3.0), (ru0, rv1 - 3.0, ru1, rv1), (ru0, rv0, ru0 + 3.0, rv1),
                 (ru1 - 3.0, rv0, ru1, rv1)):
        if rng.random() < 0.5:
            n = int(max(edge[2] - edge[0], edge[3] - edge[1]) / 9.0)
            _trees_in(plan, rng, edge, n, 1.8, 3.2)


def parking_block(plan: Plan, rng, names: NamePool, r: Rect, info: dict):
    """A public surface car park, usually named after a street, with a small kiosk."""
    u0, v0, u1, v1 = r
    plan.area(r, "lawn", _jitter(rng, LAWN, 8))
    lot_r = (u0 + 2.5, v0 + 2.5, u1 - 2.5, v1 - 2.5)
    name = names.car_park(None) if rng.random() < 0.8 else ""
    parking_lot(plan, rng, lot_r, name, None, info, max_long_m=100.0, max_short_m=70.0)
    _trees_in(plan, rng, (u0, v0, u1, v0 + 2.5), int((u1 - u0) / 12), 1.8, 3.0)


def _named_grass(plan: Plan, rng, names: NamePool, r: Rect, jitter: float, category: str) -> None:
    """A grass area over `r`, a named landmark ("Ground", a park name) where its centre is on the map."""
    poly = plan.area(r, "grass", _jitter(rng, GRASS, jitter))
    item = Item("Ground", poly, 0.0, names.park(), dict(category=category))
    if plan.inside_map(item.centre):
        plan.items.append(item)


def park(plan: Plan, rng, names: NamePool, r: Rect, info: dict):
    """A named park: grass, crossing paths, tree clumps, sometimes a pond, a playground and a cafe."""
    u0, v0, u1, v1 = r
    _named_grass(plan, rng, names, r, 6, "park")
    cu = rng.uniform(u0 + 0.35 * (u1 - u0), u0 + 0.65 * (u1 - u0))
    cv = rng.uniform(v0 + 0.35 * (v1 - v0), v0 + 0.65 * (v1 - v0))
    ends = [(u0, rng.uniform(v0, v1)), (u1, rng.uniform(v0, v1)), (rng.uniform(u0, u1), v0), (rng.uniform(u0, u1), v1)]
    for e in ends[: int(rng.integers(2, 5))]:
        ctrl = ((e[0] + cu) / 2 + rng.normal(0, 8), (e[1] + cv) / 2 + rng.normal(0, 8))
        ts = np.linspace(0, 1, 16)[:, None]
        pts = (1 - ts) ** 2 * np.array(e) + 2 * (1 - ts) * ts * np.array(ctrl) + ts ** 2 * np.array((cu, cv))
        plan.line(pts, rng.uniform(2.5, 3.5), _jitter(rng, PATH, 6))
    if rng.random() < 0.35:
        pu, pv = rng.uniform(u0 + 15, max(u0 + 16, u1 - 15)), rng.uniform(v0 + 15, max(v0 + 16, v1 - 15))
        a, b = rng.uniform(6, 14), rng.uniform(4, 9)
        ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
        pts = np.stack([pu + a * np.cos(ang) * (1 + 0.1 * np.sin(3 * ang)), pv + b * np.sin(ang)], 1)
        plan.area(pts, "water", (58, 82, 86), -0.5)
    if rng.random() < 0.5:
        pu, pv = rng.uniform(u0 + 5, max(u0 + 6, u1 - 25)), rng.uniform(v0 + 5, max(v0 + 6, v1 - 20))
        plan.area((pu, pv, pu + rng.uniform(12, 20), pv + rng.uniform(10, 15)), "play", (170, 84, 70))
    for _ in range(int(rng.integers(3, 8))):
        cu2, cv2 = rng.uniform(u0, u1), rng.uniform(v0, v1)
        rad = rng.uniform(6, 16)
        _trees_in(plan, rng, (max(u0, cu2 - rad), max(v0, cv2 - rad), min(u1, cu2 + rad), min(v1, cv2 + rad)),
                  int(rng.integers(3, 9)), 2.5, 6.0)
    if rng.random() < 0.3:
        pu, pv = rng.uniform(u0 + 8, max(u0 + 9, u1 - 20)), rng.uniform(v0 + 8, max(v0 + 9, v1 - 15))
        plan.building([(pu, pv, pu + rng.uniform(8, 14), pv + rng.uniform(6, 9))], "flat", "light grey",
                      rng.uniform(3.5, 5.0), 0.0, "u", rng=rng, category="pavilion")


def _pitch_lines(plan, r: Rect, along_u: bool):
    """Football pitch markings inside r: touchlines, halfway line, centre circle, penalty boxes."""
    u0, v0, u1, v1 = r
    W = MARK_WHITE
    plan.line([(u0, v0), (u1, v0), (u1, v1), (u0, v1), (u0, v0)], 0.12, W)
    cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
    ang = np.linspace(0, 2 * np.pi, 48)
    rad = min(9.15, 0.15 * min(u1 - u0, v1 - v0))
    plan.line(np.stack([cu + rad * np.cos(ang), cv + rad * np.sin(ang)], 1), 0.12, W)
    if along_u:
        plan.line([(cu, v0), (cu, v1)], 0.12, W)
        bd, bw = min(16.5, 0.15 * (u1 - u0)), min(40.3, 0.6 * (v1 - v0))
        for x0, sg in ((u0, 1), (u1, -1)):
            plan.line([(x0, cv - bw / 2), (x0 + sg * bd, cv - bw / 2), (x0 + sg * bd, cv + bw / 2),
                       (x0, cv + bw / 2)], 0.12, W)
    else:
        plan.line([(u0, cv), (u1, cv)], 0.12, W)
        bd, bw = min(16.5, 0.15 * (v1 - v0)), min(40.3, 0.6 * (u1 - u0))
        for y0, sg in ((v0, 1), (v1, -1)):
            plan.line([(cu - bw / 2, y0), (cu - bw / 2, y0 + sg * bd), (cu + bw / 2, y0 + sg * bd),
                       (cu + bw / 2, y0)], 0.12, W)


def sports(plan: Plan, rng, names: NamePool, r: Rect, info: dict):
    """A named recreation ground: striped pitches, tennis courts, a clubhouse, trees round the edge."""
    u0, v0, u1, v1 = r
    _named_grass(plan, rng, names, r, 5, "recreation ground")
    along_u = (u1 - u0) >= (v1 - v0)
    L, Wd = (u1 - u0, v1 - v0) if along_u else (v1 - v0, u1 - u0)
    pl, pw = min(100.0, L - 10), min(64.0, Wd - 12)
    if pl > 40 and pw > 25:
        if along_u:
            pr = (u0 + 5, v0 + 6, u0 + 5 + pl, v0 + 6 + pw)
        else:
            pr = (u0 + 6, v0 + 5, u0 + 6 + pw, v0 + 5 + pl)
        stripes = 10
        for k in range(stripes):
            if along_u:
                sr = (pr[0] + k * pl / stripes, pr[1], pr[0] + (k + 1) * pl / stripes, pr[3])
            else:
                sr = (pr[0], pr[1] + k * pl / stripes, pr[2], pr[1] + (k + 1) * pl / stripes)
            plan.area(sr, "pitch", (86, 136, 60) if k % 2 else (98, 150, 68))
        _pitch_lines(plan, pr, along_u)
        it = Item("Ground", plan.rect_w(pr), 0.0, "", dict(category="football pitch"))
        if plan.inside_map(it.centre):
            plan.items.append(it)
        rest = (pr[2] + 4, v0 + 3, u1 - 3, v1 - 3) if along_u else (u0 + 3, pr[3] + 4, u1 - 3, v1 - 3)
    else:
        rest = r
    ru0, rv0, ru1, rv1 = rest
    if ru1 - ru0 > 20 and rv1 - rv0 > 38:
        n = int(min(3, (ru1 - ru0) // 18))
        court_col = {"green": (62, 120, 84), "blue": (52, 86, 140), "red": (156, 80, 62)}
        cname = ["green", "blue", "red"][int(rng.integers(3))]
        for k in range(n):
            cr = (ru0 + k * 18.0, rv0, ru0 + k * 18.0 + 17.0, rv0 + 36.0)
            plan.area(cr, "court", court_col[cname])
            a0, b0 = cr[0] + 3.0, cr[1] + 6.4
            plan.line([(a0, b0), (a0 + 10.97, b0), (a0 + 10.97, b0 + 23.77), (a0, b0 + 23.77), (a0, b0)], 0.08,
                      MARK_WHITE)
            plan.line([(a0, b0 + 11.885), (a0 + 10.97, b0 + 11.885)], 0.1, (240, 240, 240))
            plan.line([(a0 + 1.37, b0), (a0 + 1.37, b0 + 23.77)], 0.06, MARK_WHITE)
            plan.line([(a0 + 9.6, b0), (a0 + 9.6, b0 + 23.77)], 0.06, MARK_WHITE)
        if n:
            it = Item("Ground", plan.rect_w((ru0, rv0, ru0 + n * 18.0 - 1.0, rv0 + 36.0)), 0.0, "",
                      dict(category="tennis courts", surface=cname))
            if plan.inside_map(it.centre):
                plan.items.append(it)
        if rv1 - rv0 > 55 and ru1 - ru0 > 20:
            plan.building([(ru0, rv1 - 14, ru0 + min(22.0, ru1 - ru0 - 2), rv1 - 3)], "flat", _pick(rng, FLAT_ROOF_P),
                          rng.uniform(3.5, 5.5), 0.0, "u", rng=rng, units=1, category="clubhouse")
    for edge in ((u0, v0, u1, v0 + 3.0), (u0, v1 - 3.0, u1, v1)):
        _trees_in(plan, rng, edge, int((u1 - u0) / 10), 2.5, 4.5)


def institution(plan: Plan, rng, names: NamePool, r: Rect, info: dict):
    """A church with its churchyard, a school with playground and field, or a college round a court."""
    u0, v0, u1, v1 = r
    kind = rng.random()
    cambridge = plan.bounds.name.startswith("cambridge")
    if kind < 0.4:
        plan.area(r, "grass", _jitter(rng, GRASS, 6))
        cu = (u0 + u1) / 2 + rng.uniform(-0.15, 0.15) * (u1 - u0)
        cv = (v0 + v1) / 2 + rng.uniform(-0.15, 0.15) * (v1 - v0)
        nl, nw = min(rng.uniform(30, 45), 0.7 * (u1 - u0)), min(rng.uniform(10, 14), 0.3 * (v1 - v0))
        nave = (cu - nl / 2, cv - nw / 2, cu + nl / 2, cv + nw / 2)
        tl, tw = min(nw * 2.2, 0.6 * (v1 - v0)), nw * 0.9
        tr = (cu + nl * 0.15 - tw / 2, cv - tl / 2, cu + nl * 0.15 + tw / 2, cv + tl / 2)
        ts = min(7.0, nw * 0.7)
        tower = (cu - nl / 2 - ts, cv - ts / 2, cu - nl / 2 + 0.5, cv + ts / 2)
        roof = "dark grey" if rng.random() < 0.6 else "grey"
        church = plan.building([nave, tr, tower], "gable", roof, rng.uniform(9.0, 13.0), rng.uniform(4.0, 6.0), "u",
                               name=names.church(), rng=rng, category="church", shape="cross-shaped")
        if church is not None:
            plan.roofs.append(RoofPart(plan.rect_w(tower), plan.wdir((1, 0)), "flat", rng.uniform(22.0, 32.0), 0.0,
                                       ROOF_COLOURS["grey"]))
            church.height_m = plan.roofs[-1].eave_m
        plan.line([(u0 + 4, cv), (nave[0] - ts - 1, cv)], 2.0, _jitter(rng, PATH, 5))
        for _ in range(int(rng.integers(12, 30))):
            tu, tv = rng.uniform(u0 + 2, u1 - 2), rng.uniform(v0 + 2, v1 - 2)
            if not (nave[0] - 10 < tu < nave[2] + 4 and tr[1] - 4 < tv < tr[3] + 4):
                plan.tree(tu, tv, rng.uniform(2.5, 5.5), rng.uniform(9, 15), int(rng.integers(3)))
    elif kind < 0.7 and not (cambridge and kind > 0.6):
        plan.area(r, "grass", _jitter(rng, GRASS, 6))
        long_u = (u1 - u0) >= (v1 - v0)
        bl = 0.55 * ((u1 - u0) if long_u else (v1 - v0))
        bw = rng.uniform(12, 16)
        wing = rng.uniform(18, 30)
        if long_u:
            a = (u0 + 4, v0 + 4, u0 + 4 + bl, v0 + 4 + bw)
            b = (u0 + 4, v0 + 4, u0 + 4 + bw, v0 + 4 + bw + wing)
            yard = (u0 + 4 + bw + 4, v0 + 4 + bw + 4, u0 + 4 + bl, min(v1 - 4, v0 + 4 + bw + wing + 10))
            field_r = (u0 + 4 + bl + 6, v0 + 4, u1 - 4, v1 - 4)
        else:
            a = (u0 + 4, v0 + 4, u0 + 4 + bw, v0 + 4 + bl)
            b = (u0 + 4, v0 + 4, u0 + 4 + bw + wing, v0 + 4 + bw)
            yard = (u0 + 4 + bw + 4, v0 + 4 + bw + 4, min(u1 - 4, u0 + 4 + bw + wing + 10), v0 + 4 + bl)
            field_r = (u0 + 4, v0 + 4 + bl + 6, u1 - 4, v1 - 4)
        plan.building([a, b], "flat", _pick(rng, FLAT_ROOF_P), rng.uniform(8.0, 12.0), 0.0, "u",
                      name=names.school(), rng=rng, units=int(rng.integers(1, 4)), category="school")
        plan.area(yard, "play", (96, 98, 102))
        cu, cv = (yard[0] + yard[2]) / 2, (yard[1] + yard[3]) / 2
        plan.line([(yard[0] + 2, cv), (yard[2] - 2, cv)], 0.12, MARK_YELLOW)
        if field_r[2] - field_r[0] > 30 and field_r[3] - field_r[1] > 25:
            plan.area(field_r, "pitch", (98, 146, 66))
            fr = (field_r[0] + 4, field_r[1] + 4, field_r[2] - 4, field_r[3] - 4)
            _pitch_lines(plan, fr, (fr[2] - fr[0]) >= (fr[3] - fr[1]))
            it = Item("Ground", plan.rect_w(field_r), 0.0, "", dict(category="school field"))
            if plan.inside_map(it.centre):
                plan.items.append(it)
        _trees_in(plan, rng, (u0, v1 - 4, u1, v1), int((u1 - u0) / 12), 2.0, 4.0)
    else:
        plan.area(r, "lawn", _jitter(rng, LAWN, 6))
        m = 5.0
        cu0, cv0 = u0 + m, v0 + m
        cu1 = min(u1 - m, u0 + m + rng.uniform(55, 80))
        cv1 = min(v1 - m, v0 + m + rng.uniform(50, 75))
        d = rng.uniform(9, 13)
        wings = [(cu0, cv0, cu1, cv0 + d), (cu0, cv0, cu0 + d, cv1), (cu1 - d, cv0, cu1, cv1)]
        roof = "brown" if rng.random() < 0.5 else "dark grey"
        plan.building(wings, "gable", roof, rng.uniform(10.0, 14.0), rng.uniform(3.0, 4.5), "u",
                      name=names.college() if rng.random() < 0.6 else names.hall(), rng=rng, category="college",
                      shape="U-shaped")
        court = (cu0 + d + 1, cv0 + d + 1, cu1 - d - 1, cv1 - 1)
        if court[2] - court[0] > 8 and court[3] - court[1] > 8:
            plan.area(court, "pitch", (104, 150, 72))
            cu, cv = (court[0] + court[2]) / 2, (court[1] + court[3]) / 2
            plan.line([(court[0], cv), (court[2], cv)], 1.6, _jitter(rng, PATH, 4))
            plan.line([(cu, court[1]), (cu, court[3])], 1.6, _jitter(rng, PATH, 4))
            it = Item("Ground", plan.rect_w(court), 0.0, "", dict(category="lawn"))
            if plan.inside_map(it.centre):
                plan.items.append(it)
        _trees_in(plan, rng, (cu1 + 3, v0 + 3, u1 - 3, v1 - 3), int(rng.integers(4, 14)), 3.0, 6.0)
        if v1 - cv1 > 25:
            _trees_in(plan, rng, (u0 + 3, cv1 + 3, u1 - 3, v1 - 3), int(rng.integers(3, 10)), 3.0, 6.0)


def offices(plan: Plan, rng, names: NamePool, r: Rect, info: dict):
    """Mid- and high-rise flats, offices or a hotel with flat roofs, a small car park, lawns and trees."""
    u0, v0, u1, v1 = r
    plan.area(r, "lawn", _jitter(rng, LAWN, 8))
    paved = (u0 + 2.0, v0 + 2.0, u1 - 2.0, v1 - 2.0)
    if rng.random() < 0.4:
        plan.area(paved, "sidewalk", _jitter(rng, (150, 148, 142), 6))
    placed: list[Rect] = []
    n_named = 0
    for _ in range(int(rng.integers(4, 11))):
        for _try in range(30):
            a, b = rng.uniform(14, 45), rng.uniform(12, 24)
            if rng.random() < 0.5:
                a, b = b, a
            if a > u1 - u0 - 6 or b > v1 - v0 - 6:
                continue
            pu, pv = rng.uniform(u0 + 3, u1 - 3 - a), rng.uniform(v0 + 3, v1 - 3 - b)
            rect = (pu, pv, pu + a, pv + b)
            if any(not (rect[2] + 4 < q[0] or q[2] + 4 < rect[0] or rect[3] + 4 < q[1] or q[3] + 4 < rect[1])
                   for q in placed):
                continue
            rects = [rect]
            if rng.random() < 0.35 and a > 18 and b > 12:  # L-shape: cut a corner away
                cut_u, cut_v = a * rng.uniform(0.35, 0.6), b * rng.uniform(0.4, 0.6)
                rects = [(pu, pv, pu + a, pv + b - cut_v), (pu, pv + b - cut_v, pu + a - cut_u, pv + b)]
            placed.append(rect)
            tall = rng.random() < 0.3
            h = rng.uniform(22.0, 40.0) if tall else rng.uniform(10.0, 20.0)
            name, cat = "", "flats" if rng.random() < 0.5 else "office"
            if n_named < 2 and rng.random() < 0.55:
                k = rng.random()
                name, cat = (names.office(), "office") if k < 0.5 else (names.hotel(), "hotel") if k < 0.7 else (
                    names.hall(), "hall")
                n_named += 1
            plan.building(rects, "flat", _pick(rng, FLAT_ROOF_P), h, 0.0, "u", name=name, rng=rng,
                          units=int(rng.integers(1, 6)), category=cat)
            break
    # a car park in the largest free strip
    best = None
    for side in ("u0", "u1", "v0", "v1"):
        for depth in (40.0, 30.0, 18.0):
            strip, _ = _sub(r, side, depth)
            if all(strip[2] <= q[0] - 2 or q[2] + 2 <= strip[0] or strip[3] <= q[1] - 2 or q[3] + 2 <= strip[1]
                   for q in placed):
                area = (strip[2] - strip[0]) * (strip[3] - strip[1])
                if best is None or area > best[0]:
                    best = (area, strip)
                break
    avoid = list(placed)
    if best is not None:
        s = best[1]
        lot = parking_lot(plan, rng, (s[0] + 2, s[1] + 2, s[2] - 2, s[3] - 2), "", None, info)
        if lot is not None:
            avoid.append(s)
    _trees_in(plan, rng, r, int(rng.integers(4, 14)), 2.0, 4.5, avoid=tuple(avoid))


BLOCK_USES = {"residential": residential, "commercial": commercial, "park": park, "sports": sports,
              "institution": institution, "offices": offices, "parking": parking_block}
