"""CityNav metrics as the released evaluators compute them: 2-D in xy, success within 20 m.

Per episode, with p_t the logged positions (p_0 the start, p_T the final one) and g the target:
  NE  = || p_T - g ||                               (navigation error, metres)
  SR  = [ || p_T - g || <= 20 ]                     (success)
  OSR = [ min_t || p_t - g || <= 20 ]               (oracle success)
  SPL = S * l* / max(l, l*, 0.01), l = sum_t || p_t - p_{t-1} ||, l* = || p_0 - g ||
Benchmarks report the means over the episodes of a split (and of each difficulty): `summarise`, the one
summary the evaluator, training's validation and the benches use, adds standard errors and how the
episodes ended. A 3-D variant (distances with z) is computed as a labelled diagnostic only: it is not the
benchmark's number.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from itertools import pairwise
from pathlib import Path

import numpy as np

from hett_uav.citynav.layout import DIFFICULTIES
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

    def record(self) -> dict:
        """The episode as a `summarise` record: its metrics, difficulty and (diagnostic) 3-D distance and success."""
        return {**self.metrics(), "difficulty": self.difficulty, "ne_3d_m": self.ne_3d, "success_3d": self.success_3d}

    def to_json(self) -> dict:
        d = asdict(self)
        d["episode_id"] = list(self.episode_id)
        d.update(self.metrics())
        return d


def episode_metrics(trajectory: Sequence[Sequence[float]], target_xy: Sequence[float]) -> dict[str, float]:
    """NE, success, oracle success, SPL and path length of one logged trajectory of (x, y, ...) poses."""
    xy = [(p[0], p[1]) for p in trajectory]
    ok = success(xy[-1], target_xy)
    length = path_length(xy)
    return {"ne_m": navigation_error(xy[-1], target_xy), "success": float(ok),
            "oracle_success": float(oracle_success(xy, target_xy)),
            "spl": spl(ok, length, navigation_error(xy[0], target_xy)), "path_length_m": length}


#: How an episode ended, by the `end_reason` its record carries: the agent's own stop or the step limit
#: (or leaving the map, where the flight is truncated there: `fly_batch(end_off_map=True)`, `CityNavEnv`).
END_KINDS = {"progress": "stop", "goal": "stop", "stop": "stop", "arrived": "stop", "at_target": "stop",
             "end_of_path": "stop", "max_steps": "step_limit", "max_calls": "step_limit", "left_map": "left_map"}


def end_kind(reason: str) -> str:
    """'stop', 'step_limit' or 'left_map' for a record's end_reason (unknown reasons count as 'stop')."""
    return END_KINDS.get(reason, "stop")


def standard_error_pct(values: Sequence[float]) -> float:
    """The standard error of a mean of per-episode values (in [0, 1], or two rows' paired differences in
    [-1, 1]), in points (%): 100 sd / sqrt(n), which for a success rate p is 100 sqrt(p (1 - p) / n)
    (population sd; 0 for n < 2)."""
    n = len(values)
    if n < 2:
        return 0.0
    return 100.0 * float(np.std(np.asarray(values, dtype=np.float64))) / math.sqrt(n)


Diagnostics = Callable[[Sequence[dict]], dict]


def summarise(records: Iterable[dict | EpisodeResult], diagnostics: Diagnostics | None = None) -> dict[str, dict]:
    """The benchmark's summary of one split's episodes: rows "all" and one per difficulty present, each
    with n, NE (m), SR, OSR, SPL (%), the standard error of each (`*_se_pct`, `ne_se_m`) and how the
    episodes ended (`end_reasons`, see `_end_reasons`). A record is a dict with at least ne_m, success,
    oracle_success and spl (`episode_metrics`; the evaluator's episode records), or an `EpisodeResult`.
    `diagnostics(records)`, if given, adds its keys to every row (e.g. the evaluator's goal error)."""
    episodes = [r.record() if isinstance(r, EpisodeResult) else r for r in records]
    groups: dict[str, list[dict]] = {"all": episodes}
    for d in DIFFICULTIES:
        sel = [e for e in episodes if e.get("difficulty") == d]
        if sel:
            groups[d] = sel
    out = {}
    for name, eps in groups.items():
        n = len(eps)
        if n == 0:
            out[name] = {"n": 0, "ne_m": float("nan"), "sr_pct": 0.0, "osr_pct": 0.0, "spl_pct": 0.0}
            continue
        out[name] = {
            "n": n,
            "ne_m": sum(e["ne_m"] for e in eps) / n,
            "sr_pct": 100.0 * sum(e["success"] for e in eps) / n,
            "osr_pct": 100.0 * sum(e["oracle_success"] for e in eps) / n,
            "spl_pct": 100.0 * sum(e["spl"] for e in eps) / n,
            "sr_se_pct": standard_error_pct([e["success"] for e in eps]),
            "osr_se_pct": standard_error_pct([e["oracle_success"] for e in eps]),
            "spl_se_pct": standard_error_pct([e["spl"] for e in eps]),
            "ne_se_m": standard_error_pct([e["ne_m"] for e in eps]) / 100.0,
            "end_reasons": _end_reasons(eps),
            **(diagnostics(eps) if diagnostics is not None else {}),
        }
    return out


def _end_reasons(episodes: Sequence[dict]) -> dict[str, int]:
    """Episodes ended by the agent's stop, by the step limit, by leaving the map (truncated flights only);
    `off_map_at_end`: episodes whose last pose is off the map, whatever ended them (the released
    evaluators, and so `evaluate`, do not end an episode there); `successes_by_stop`: successful
    episodes that ended by the agent's stop. A record without `end_reason` counts as a stop."""
    out = {"stop": 0, "step_limit": 0, "left_map": 0, "off_map_at_end": 0, "successes_by_stop": 0}
    for e in episodes:
        kind = end_kind(e.get("end_reason", "stop"))
        out[kind] += 1
        out["off_map_at_end"] += int(bool(e.get("off_map_at_end")))
        out["successes_by_stop"] += int(kind == "stop" and bool(e.get("success")))
    return out


def diagnostic_3d(records: Sequence[dict]) -> dict:
    """Diagnostic only (not the benchmark's number, which is 2-D): the mean final 3-D distance and the
    3-D SR (`EpisodeResult.success_3d`) of records that carry them (`EpisodeResult.record`); {} when none does."""
    rows = [e for e in records if "ne_3d_m" in e]
    if not rows:
        return {}
    return {"ne_3d_m": sum(float(e["ne_3d_m"]) for e in rows) / len(rows),
            "sr_3d_pct": 100.0 * sum(bool(e["success_3d"]) for e in rows) / len(rows)}


def by_split(results: Iterable[EpisodeResult], diagnostics: Diagnostics | None = None) -> dict[str, dict]:
    """{split: summarise(that split's results)} for results of several splits, in first-seen order."""
    groups: dict[str, list[EpisodeResult]] = {}
    for r in results:
        groups.setdefault(r.split, []).append(r)
    return {split: summarise(rs, diagnostics) for split, rs in groups.items()}


def _pm(value: float, se: float | None) -> str:
    return f"{value:.2f}" if se is None else f"{value:.2f} +- {se:.2f}"


def format_table(summary: dict[str, dict], label: str = "subset") -> str:
    """A `summarise` result (rows by subset) as a text table: NE in metres, SR / OSR / SPL in percent with
    their standard errors, how the episodes ended, and the 3-D diagnostic where the rows have it."""
    w = max([len(label), *map(len, summary)]) + 2
    lines = [f"{label:<{w}}{'n':>6}{'NE m':>9}{'SR % +- SE':>16}{'OSR % +- SE':>16}{'SPL % +- SE':>16}"
             f"   ends: stop / step limit (off the map)"]
    for name, m in summary.items():
        if not m.get("n"):
            continue
        ends = m.get("end_reasons", {})
        diag = f"   3-D diag. SR {m['sr_3d_pct']:.2f} %" if "sr_3d_pct" in m else ""
        lines.append(f"{name:<{w}}{m['n']:>6}{m['ne_m']:>9.1f}"
                     f"{_pm(m['sr_pct'], m.get('sr_se_pct')):>16}{_pm(m['osr_pct'], m.get('osr_se_pct')):>16}"
                     f"{_pm(m['spl_pct'], m.get('spl_se_pct')):>16}   "
                     f"{ends.get('stop', 0)} / {ends.get('step_limit', 0)} ({ends.get('off_map_at_end', 0)}){diag}")
    return "\n".join(lines)


def write_summary(path: str | Path, summary: dict, results: Iterable[EpisodeResult] | None = None) -> None:
    """Write a summary (and, if given, the per-episode results) as JSON, atomically."""
    doc = {"metrics": summary, "success_radius_m": SUCCESS_RADIUS_M, "distance": "2-D (xy)"}
    if results is not None:
        doc["episodes"] = [r.to_json() for r in results]
    write_json(path, doc, indent=1)
