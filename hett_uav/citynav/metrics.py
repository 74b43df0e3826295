"""CityNav metrics as the released evaluators compute them: 2-D in xy, success within 20 m.

Per episode, with p_t the logged positions (p_0 the start, p_T the final one) and g the target:
  NE  = || p_T - g ||                               (navigation error, metres)
  SR  = [ || p_T - g || <= 20 ]                     (success)
  OSR = [ min_t || p_t - g || <= 20 ]               (oracle success)
  SPL = S * l* / max(l, l*, 0.01), l = sum_t || p_t - p_{t-1} ||, l* = || p_0 - g ||
Benchmarks report the means over the episodes of a split (and of each difficulty). A 3-D variant
(distances with z) is computed as a labelled diagnostic only: it is not the benchmark's number.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from itertools import pairwise
from pathlib import Path

from hett_uav.io import write_json

SUCCESS_RADIUS_M = 20.0
_MIN_LENGTH_M = 0.01


def _dist(a: Sequence[float], b: Sequence[float], dims: int = 2) -> float:
    return math.sqrt(sum((float(a[i]) - float(b[i])) ** 2 for i in range(dims)))


def navigation_error(final_xy: Sequence[float], goal_xy: Sequence[float]) -> float:
    """NE: 2-D distance from the final position to the target, metres."""
    return _dist(final_xy, goal_xy)


def success(final_xy: Sequence[float], goal_xy: Sequence[float], radius_m: float = SUCCESS_RADIUS_M) -> bool:
    """SR term: the final position is within radius_m (20 m) of the target, in 2-D."""
    return navigation_error(final_xy, goal_xy) <= radius_m


def oracle_success(positions_xy: Sequence[Sequence[float]], goal_xy: Sequence[float],
                   radius_m: float = SUCCESS_RADIUS_M) -> bool:
    """OSR term: some logged position came within radius_m of the target, in 2-D."""
    return any(_dist(p, goal_xy) <= radius_m for p in positions_xy)


def path_length(positions_xy: Sequence[Sequence[float]]) -> float:
    """l: the 2-D length of the executed path (sum of the steps between logged positions)."""
    return sum(_dist(a, b) for a, b in pairwise(positions_xy))


def spl(succeeded: bool, length_m: float, shortest_m: float) -> float:
    """SPL term: S * l* / max(l, l*, 0.01), with l* the straight-line start-to-target distance."""
    return float(succeeded) * shortest_m / max(length_m, shortest_m, _MIN_LENGTH_M)


@dataclass
class EpisodeResult:
    """One evaluated episode: its identity, the logged positions (x, y, z) and the target (x, y, z)."""

    episode_id: tuple[str, int, int]
    split: str
    positions: list[tuple[float, float, float]]
    goal: tuple[float, float, float]
    difficulty: str | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if not self.positions:
            raise ValueError(f"episode {self.episode_id}: no logged positions")
        self.positions = [tuple(float(v) for v in p[:3]) for p in self.positions]
        self.goal = tuple(float(v) for v in self.goal[:3])
        self.episode_id = tuple(self.episode_id)

    @property
    def ne(self) -> float:
        return navigation_error(self.positions[-1], self.goal)

    @property
    def success(self) -> bool:
        return success(self.positions[-1], self.goal)

    @property
    def oracle_success(self) -> bool:
        return oracle_success(self.positions, self.goal)

    @property
    def path_length(self) -> float:
        return path_length(self.positions)

    @property
    def shortest_path_length(self) -> float:
        return _dist(self.positions[0], self.goal)

    @property
    def spl(self) -> float:
        return spl(self.success, self.path_length, self.shortest_path_length)

    @property
    def ne_3d(self) -> float:
        """Diagnostic only: final 3-D distance (includes the altitude above the target)."""
        return _dist(self.positions[-1], self.goal, 3)

    @property
    def success_3d(self) -> bool:
        """Diagnostic only: 3-D distance within 20 m (lower than the benchmark's 2-D SR)."""
        return self.ne_3d <= SUCCESS_RADIUS_M

    def metrics(self) -> dict:
        return {"ne_m": self.ne, "success": self.success, "oracle_success": self.oracle_success,
                "spl": self.spl, "path_length_m": self.path_length}

    def to_json(self) -> dict:
        d = asdict(self)
        d["episode_id"] = list(self.episode_id)
        d.update(self.metrics())
        return d


def _aggregate(results: list[EpisodeResult]) -> dict:
    n = len(results)
    if n == 0:
        return {"n": 0}
    return {
        "n": n,
        "ne_m": sum(r.ne for r in results) / n,
        "sr": sum(r.success for r in results) / n,
        "osr": sum(r.oracle_success for r in results) / n,
        "spl": sum(r.spl for r in results) / n,
        "path_length_m": sum(r.path_length for r in results) / n,
        "diagnostic_3d": {"ne_3d_m": sum(r.ne_3d for r in results) / n,
                          "sr_3d": sum(r.success_3d for r in results) / n,
                          "note": "3-D distances, diagnostic only; the benchmark is 2-D"},
    }


def summarise(results: Iterable[EpisodeResult], by_difficulty: bool = True) -> dict:
    """{split: {"all": metrics, "easy": ..., ...}}; sr / osr / spl are fractions in [0, 1]."""
    by_split: dict[str, list[EpisodeResult]] = {}
    for r in results:
        by_split.setdefault(r.split, []).append(r)
    out: dict[str, dict] = {}
    for split, rs in by_split.items():
        entry = {"all": _aggregate(rs)}
        if by_difficulty:
            for d in ("easy", "medium", "hard"):
                sub = [r for r in rs if r.difficulty == d]
                if sub:
                    entry[d] = _aggregate(sub)
        out[split] = entry
    return out


def format_table(summary: dict) -> str:
    """The summary as a text table: NE in metres, SR / OSR / SPL in percent."""
    lines = [f"{'split':<14}{'subset':<8}{'n':>7}{'NE m':>9}{'SR %':>8}{'OSR %':>8}{'SPL %':>8}   (3-D diag. SR %)"]
    for split, entry in summary.items():
        for subset, m in entry.items():
            if not m.get("n"):
                continue
            lines.append(f"{split:<14}{subset:<8}{m['n']:>7}{m['ne_m']:>9.1f}{100 * m['sr']:>8.2f}"
                         f"{100 * m['osr']:>8.2f}{100 * m['spl']:>8.2f}   ({100 * m['diagnostic_3d']['sr_3d']:.2f})")
    return "\n".join(lines)


def write_summary(path: str | Path, summary: dict, results: Iterable[EpisodeResult] | None = None) -> None:
    """Write the summary (and, if given, the per-episode results) as JSON, atomically."""
    doc = {"metrics": summary, "success_radius_m": SUCCESS_RADIUS_M, "distance": "2-D (xy)"}
    if results is not None:
        doc["episodes"] = [r.to_json() for r in results]
    write_json(path, doc, indent=1)
