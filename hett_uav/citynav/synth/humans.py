"""Human-like demonstration flights: approach the named landmark, search, overshoot, place a marker.

Calibrated so that the final markers score like CityNav's human row (SR@20 m about 88 %, NE about 9-10 m,
OSR about 95 %, SPL about 0.6): most markers land within a few metres of the target, some 10-30 m off
(a neighbouring look-alike), a few beyond 30 m (which the episode filter drops).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hett_uav.citynav.mapinfo import MapBounds

FLY_ALT_AGL_M = 50.0
POSE_SPACING_M = 3.0
START_RANGE_M = (100.0, 350.0)


@dataclass
class Flight:
    trajectory: list[list[float]]  # (x, y, z, yaw_rad, pitch_rad)
    markers: list[tuple[float, float]]  # xy of each marker placed; the last is final
    dist_marker_to_target_m: float
    dist_start_to_target_m: float


def marker_error_m(rng) -> float:
    """How far from the target the final marker lands (2-D metres): a mixture fitted to CityNav's humans."""
    u = rng.random()
    if u < 0.68:
        return float(min(rng.rayleigh(4.2), 19.5))
    if u < 0.86:
        return float(rng.uniform(10.0, 20.0))
    if u < 0.97:
        return float(rng.uniform(20.0, 30.0))
    return float(rng.uniform(30.0, 55.0))


def _clamp(b: MapBounds, p, margin: float = 3.0) -> np.ndarray:
    return np.array([min(max(p[0], b.x_min + margin), b.x_max - margin),
                     min(max(p[1], b.y_min + margin), b.y_max - margin)])


def _start(rng, b: MapBounds, target: np.ndarray) -> np.ndarray:
    """A start point 100-350 m from the target inside the map (shorter where the map is too small)."""
    lo, hi = START_RANGE_M
    d = rng.uniform(lo, hi)
    best = None
    for k in range(80):
        a = rng.uniform(-math.pi, math.pi)
        p = target + d * np.array([math.cos(a), math.sin(a)])
        if b.x_min + 3 <= p[0] <= b.x_max - 3 and b.y_min + 3 <= p[1] <= b.y_max - 3:
            return p
        q = _clamp(b, p)
        if best is None or np.linalg.norm(q - target) > np.linalg.norm(best - target):
            best = q
        if k > 20:
            d = max(lo * 0.5, d * 0.96)
    return best


def _chaikin(pts: np.ndarray, iterations: int = 2) -> np.ndarray:
    for _ in range(iterations):
        a, b = pts[:-1], pts[1:]
        mid = np.empty((2 * len(a), pts.shape[1]))
        mid[0::2] = 0.75 * a + 0.25 * b
        mid[1::2] = 0.25 * a + 0.75 * b
        pts = np.concatenate([pts[:1], mid, pts[-1:]], 0)
    return pts


def _resample(pts: np.ndarray, spacing: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < spacing:
        return pts[[0, -1]]
    q = np.linspace(0.0, s[-1], int(s[-1] / spacing) + 1)
    return np.stack([np.interp(q, s, pts[:, k]) for k in range(pts.shape[1])], 1)


def _min_dist(pts: np.ndarray, p: np.ndarray) -> float:
    dense = _resample(pts, 1.0)
    return float(np.min(np.linalg.norm(dense[:, :2] - p, axis=1)))


def human_flight(rng, b: MapBounds, target_xy, landmark_xy, ground_level_m: float) -> Flight:
    """One demonstration: start at ground + 50 m, fly to the landmark, search, overshoot, mark the target.

    About 5 % of the humans are lost: they never come within 20 m of the target and mark a look-alike
    20-70 m away (the oracle-success misses of CityNav's human row).
    """
    target = np.asarray(target_xy, dtype=np.float64)
    lm = np.asarray(landmark_xy, dtype=np.float64)
    err = marker_error_m(rng)
    lost = err > 20.0 and rng.random() < 0.38
    start = _start(rng, b, target)
    back = math.atan2(start[1] - target[1], start[0] - target[0])
    for _ in range(10):
        a = back + rng.uniform(-1.2, 1.2) if lost else rng.uniform(-math.pi, math.pi)
        marker = _clamp(b, target + err * np.array([math.cos(a), math.sin(a)]), 1.0)
        wp, markers = _waypoints(rng, b, start, target, lm, marker, err, lost)
        pts = np.array([[_clamp(b, p)[0], _clamp(b, p)[1], z] for p, z in wp])
        pts = _resample(_chaikin(pts, 3), POSE_SPACING_M)
        if not lost or _min_dist(pts, target) > 21.0:
            break
    wob = np.sin(np.linspace(0, rng.uniform(3, 9), len(pts)) + rng.uniform(0, 6)) * rng.uniform(0.5, 2.0)
    d = np.gradient(pts[:, :2], axis=0) if len(pts) > 1 else np.zeros((1, 2))
    norm = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
    side = np.stack([-d[:, 1], d[:, 0]], 1) / norm
    taper = np.minimum(1.0, np.minimum(np.arange(len(pts)), np.arange(len(pts))[::-1]) / 5.0)
    pts[:, :2] += side * (wob * taper)[:, None]
    pts[0, 2] = FLY_ALT_AGL_M
    yaw = np.arctan2(d[:, 1], d[:, 0]) + rng.normal(0, 0.06, len(pts))
    yaw[0] = rng.uniform(-math.pi, math.pi)
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    pitch = -math.pi / 2 + rng.normal(0, 0.03, len(pts))
    traj = [[round(float(p[0]), 3), round(float(p[1]), 3), round(float(ground_level_m + p[2]), 3),
             round(float(y), 4), round(float(t), 4)] for p, y, t in zip(pts, yaw, pitch, strict=True)]
    traj[0][:3] = [round(float(start[0]), 3), round(float(start[1]), 3), round(ground_level_m + FLY_ALT_AGL_M, 3)]
    markers.append(marker)
    return Flight(traj, [(float(m[0]), float(m[1])) for m in markers],
                  float(np.linalg.norm(marker - target)), float(np.linalg.norm(start - target)))


def _waypoints(rng, b: MapBounds, start, target, lm, marker, err: float, lost: bool):
    """(xy, alt_agl_m) waypoints of one flight, and the provisional markers placed on the way."""
    flies_over = not lost and (err <= 20.0 or rng.random() < 0.75)
    wp = [(start, FLY_ALT_AGL_M)]
    to_t = target - start
    dist = float(np.linalg.norm(to_t))
    if rng.random() < 0.2 and dist > 80:  # early hesitation off the straight line
        perp = np.array([-to_t[1], to_t[0]]) / max(dist, 1e-6)
        wp.append((start + 0.3 * to_t + perp * rng.uniform(-35, 35), FLY_ALT_AGL_M + rng.uniform(-4, 6)))
    if np.linalg.norm(lm - start) > 25 and (not lost or np.linalg.norm(lm - target) > 28):
        wp.append((lm + rng.normal(0, 6, 2), FLY_ALT_AGL_M + rng.uniform(-8, 2)))
    markers = []
    if not lost and rng.random() < 0.25:  # a wrong turn to a look-alike, sometimes marked first
        ang = rng.uniform(-math.pi, math.pi)
        wrong = _clamp(b, target + rng.uniform(25, 55) * np.array([math.cos(ang), math.sin(ang)]))
        wp.append((wrong, rng.uniform(32, 45)))
        if rng.random() < 0.5:
            markers.append(wrong + rng.normal(0, 2, 2))
    loops = int(rng.choice([0, 0, 0, 0, 1, 1, 2]))
    centre = (marker + rng.normal(0, 3, 2)) if lost else 0.5 * (lm + target) + rng.normal(0, 6, 2)
    radius = rng.uniform(6, 12) if lost else rng.uniform(12, 26)
    ang = rng.uniform(-math.pi, math.pi)
    for _ in range(loops * 6):
        ang += rng.uniform(0.7, 1.3) * (1 if loops % 2 else -1)
        wp.append((centre + radius * np.array([math.cos(ang), math.sin(ang)]), rng.uniform(30, 46)))
    if flies_over:
        approach = target - wp[-1][0]
        n = np.linalg.norm(approach)
        u = approach / n if n > 1e-6 else np.array([1.0, 0.0])
        wp.append((target + rng.normal(0, 3, 2), rng.uniform(28, 42)))
        wp.append((target + u * rng.uniform(8, 22) + rng.normal(0, 4, 2), rng.uniform(30, 45)))
    if rng.random() < 0.3:  # a last hesitation around the chosen spot
        wp.append((marker + rng.normal(0, 8 if not lost else 4, 2), rng.uniform(30, 45)))
    wp.append((marker + rng.normal(0, 1.0, 2), rng.uniform(30, 45)))
    return wp, markers
