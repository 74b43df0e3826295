"""Grounding memory: what the agent's grounding saw where, kept as candidate target positions in xy_map.

HETT's historical grid map (`model.HistoryGrid`) pools view vectors into S x S cells of the 410 m frame
(82 m at S = 5): a cell cannot say where in its 82 m the described target was. This memory is the part
of the history that can: every view's grounding heatmap (where in the view the instruction's target
is) is reduced to a few peaks, each projected into the map frame with the pose, and merged into a list
of candidates (position in metres, score, when it was last looked at). A later decision can then move
the coarse target back to a candidate seen earlier, after the target has left the view.

    mem = GroundingMemory()
    mem.observe(score_map, pose=(x, y, z, yaw_rad), half_m=z - ground)   # image top = forward
    best = mem.best(min_score=0.3)                                        # a Candidate or None

Evidence follows the latest look: a candidate inside the current view takes the score the view gives
it now (a peak that vanished on a second look loses its score); candidates outside the view keep theirs.

Grounding sources (what produces the heatmaps) use only the camera frame, the altitude above the map
frame's ground level and the instruction: `ModelGrounding` (HETT's own instruction-to-view attention
over its 7 x 7 feature map) and `DetectorGrounding` (any detector with the rule agent's interface:
`rule.ColourDetector`, or a trained view path through `rule.ViewPathDetector`, handed to the policy).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from hett_uav.errors import HettError

#: What `PolicyConfig.memory` may name.
MEMORY_SOURCES = ("off", "model", "detector")


class GroundingMemoryError(HettError):
    """A grounding map or memory setting the memory cannot use."""


@dataclass
class Candidate:
    """One remembered place where the grounding put the target: xy_map metres, score, bookkeeping."""

    xy_map: tuple[float, float]
    score: float
    first_step: int
    last_step: int
    looks: int = 1


def view_offsets_m(rows: int, cols: int, half_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(forward_m, left_m) of every cell centre of a (rows, cols) map over a nadir view of half-side
    half_m (image top = forward, image left = the agent's left), each (rows, cols)."""
    fwd = half_m * (1.0 - (2.0 * np.arange(rows, dtype=np.float64) + 1.0) / rows)
    left = half_m * (1.0 - (2.0 * np.arange(cols, dtype=np.float64) + 1.0) / cols)
    return np.repeat(fwd[:, None], cols, 1), np.repeat(left[None, :], rows, 0)


def view_to_map(pose: Sequence[float], fwd_m, left_m):
    """A point (forward, left) metres from the view centre -> xy_map, for pose (x, y, z, yaw_rad)."""
    x, y, yaw = float(pose[0]), float(pose[1]), float(pose[3])
    c, s = math.cos(yaw), math.sin(yaw)
    return x + fwd_m * c - left_m * s, y + fwd_m * s + left_m * c


def map_to_view(pose: Sequence[float], x_m, y_m):
    """xy_map -> (forward, left) metres from the view centre of pose (x, y, z, yaw_rad)."""
    dx, dy = x_m - float(pose[0]), y_m - float(pose[1])
    c, s = math.cos(float(pose[3])), math.sin(float(pose[3]))
    return dx * c + dy * s, -dx * s + dy * c


def view_peaks(score: np.ndarray, half_m: float, k: int, min_score: float,
               sep_m: float) -> list[tuple[float, float, float]]:
    """Up to k peaks (forward_m, left_m, score) of a view's score map, strongest first, at least sep_m
    apart, each above min_score; a peak's position is the score-weighted centroid of the nearby cells
    holding at least half its score (`_centroid`: a plateau's middle, a coarse map's sub-cell position)."""
    s = np.asarray(score, np.float32)
    if s.ndim != 2 or min(s.shape) < 1:
        raise GroundingMemoryError(f"a grounding map must be 2-D, got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise GroundingMemoryError("a grounding map has non-finite values")
    rows, cols = s.shape
    cell_m = 2.0 * half_m / rows
    fwd, left = view_offsets_m(rows, cols, half_m)
    r = max(1, int(round(sep_m / 2.0 / cell_m)))
    local_max = s >= cv2.dilate(s, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    ys, xs = np.nonzero(local_max & (s > min_score))
    order = np.argsort(-s[ys, xs], kind="stable")
    out: list[tuple[float, float, float]] = []
    for i in order:
        y, x = int(ys[i]), int(xs[i])
        f, lf = float(fwd[y, x]), float(left[y, x])
        if any(math.hypot(f - pf, lf - pl) < sep_m for pf, pl, _ in out):
            continue
        f, lf = _centroid(s, fwd, left, y, x, r, 0.5 * float(s[y, x]))
        out.append((f, lf, float(s[y, x])))
        if len(out) >= k:
            break
    return out


def _centroid(s, fwd, left, y: int, x: int, r: int, floor: float, iters: int = 3) -> tuple[float, float]:
    """The weighted centroid (forward_m, left_m) of the cells >= floor within r cells, its window moved
    onto the centroid a few times (mean shift) so that it settles on the middle of a plateau."""
    rows, cols = s.shape
    for _ in range(iters):
        y0, y1, x0, x1 = max(0, y - r), min(rows, y + r + 1), max(0, x - r), min(cols, x + r + 1)
        w = s[y0:y1, x0:x1].astype(np.float64)
        w = np.where(w >= floor, w, 0.0)
        cy = float((w * np.arange(y0, y1)[:, None]).sum() / w.sum())
        cx = float((w * np.arange(x0, x1)[None, :]).sum() / w.sum())
        ny, nx = int(round(cy)), int(round(cx))
        if (ny, nx) == (y, x):
            break
        y, x = ny, nx
    f = float((w * fwd[y0:y1, x0:x1]).sum() / w.sum())
    return f, float((w * left[y0:y1, x0:x1]).sum() / w.sum())


def _sample(score: np.ndarray, half_m: float, fwd_m: float, left_m: float) -> float | None:
    """The score map's value at (forward, left) metres, None outside the view."""
    rows, cols = score.shape
    row = (half_m - fwd_m) / (2.0 * half_m) * rows
    col = (half_m - left_m) / (2.0 * half_m) * cols
    if 0 <= row < rows and 0 <= col < cols:
        return float(score[int(row), int(col)])
    return None


class GroundingMemory:
    """Candidate target positions (xy_map) with scores, merged over one episode's views."""

    def __init__(self, peaks_per_view: int = 3, min_peak_score: float = 0.0, merge_m: float = 8.0,
                 max_candidates: int = 64, rel_peak_score: float = 0.25):
        """A view's peaks are stored when above min_peak_score and rel_peak_score x the view's maximum."""
        if peaks_per_view < 1 or merge_m <= 0 or max_candidates < 1:
            raise GroundingMemoryError(f"bad memory settings: peaks_per_view={peaks_per_view}, merge_m={merge_m}, "
                               f"max_candidates={max_candidates}")
        self.peaks_per_view = peaks_per_view
        self.min_peak_score = min_peak_score
        self.rel_peak_score = rel_peak_score
        self.merge_m = merge_m
        self.max_candidates = max_candidates
        self.candidates: list[Candidate] = []
        self.views = 0

    def __len__(self) -> int:
        return len(self.candidates)

    def observe(self, score: np.ndarray | None, pose: Sequence[float], half_m: float,
                step: int | None = None) -> list[Candidate]:
        """Merge one view's score map (None: the grounding had no cue, nothing is stored) taken at pose
        (x, y, z, yaw_rad) with view half-side half_m; returns the candidates its peaks updated."""
        step = self.views if step is None else int(step)
        self.views += 1
        if score is None:
            return []
        s = np.asarray(score, np.float32)
        floor = max(self.min_peak_score, self.rel_peak_score * float(s.max()) if s.size else 0.0)
        peaks = view_peaks(s, half_m, self.peaks_per_view, floor, self.merge_m)
        touched: list[Candidate] = []
        for f, lf, sc in peaks:
            x, y = view_to_map(pose, f, lf)
            near = [c for c in self.candidates if c not in touched
                    and math.hypot(c.xy_map[0] - x, c.xy_map[1] - y) < self.merge_m]
            if near:
                c = min(near, key=lambda c: math.hypot(c.xy_map[0] - x, c.xy_map[1] - y))
                c.xy_map, c.score, c.last_step, c.looks = (x, y), sc, step, c.looks + 1
            else:
                c = Candidate((x, y), sc, step, step)
                self.candidates.append(c)
            touched.append(c)
        for c in self.candidates:
            if c in touched:
                continue
            seen = _sample(s, half_m, *map_to_view(pose, *c.xy_map))
            if seen is not None:  # in view again, not a peak any more: the latest look says how strong
                c.score, c.last_step, c.looks = seen, step, c.looks + 1
        if len(self.candidates) > self.max_candidates:
            self.candidates = sorted(self.candidates, key=lambda c: -c.score)[: self.max_candidates]
        return touched

    def best(self, min_score: float = 0.0, near_xy: Sequence[float] | None = None, sigma_m: float = 0.0,
             radius_m: float = math.inf) -> Candidate | None:
        """The strongest candidate with score >= min_score; with near_xy, only those within radius_m of it,
        and with sigma_m > 0 the score weighted by a Gaussian prior around it before choosing (the threshold
        is on the raw score)."""
        best, best_w = None, -math.inf
        for c in self.candidates:
            w = self.weight(c, min_score, near_xy, sigma_m, radius_m)
            if w is not None and w > best_w:
                best, best_w = c, w
        return best

    @staticmethod
    def weight(c: Candidate, min_score: float = 0.0, near_xy: Sequence[float] | None = None,
               sigma_m: float = 0.0, radius_m: float = math.inf) -> float | None:
        """A candidate's score under `best`'s threshold, radius and prior; None when it does not qualify."""
        if c.score < min_score or c.score <= 0.0:
            return None
        w = c.score
        if near_xy is not None:
            d2 = (c.xy_map[0] - near_xy[0]) ** 2 + (c.xy_map[1] - near_xy[1]) ** 2
            if d2 > radius_m**2:
                return None
            if sigma_m > 0:
                w *= math.exp(-0.5 * d2 / sigma_m**2)
        return w

    def as_array(self) -> np.ndarray:
        """(K, 3) float32: x_map, y_map, score of every candidate (the memory as a history input)."""
        if not self.candidates:
            return np.zeros((0, 3), np.float32)
        return np.asarray([[c.xy_map[0], c.xy_map[1], c.score] for c in self.candidates], np.float32)


# ---------------------------------------------------------------------------------------------------
# grounding sources


def view_attention_map(view_attn: Any, o, e, e_mask):
    """HETT's grounding score without a view path: the weights (B, h, w) of its instruction query's
    attention over the view's feature cells (`model.InstructionVisualAttention`), averaged over the
    heads; each map sums to 1 (uniform = 1 / (h w)). o (B, C, h, w), e (B, N, D), e_mask (B, N)."""
    weights = getattr(view_attn, "attention_weights", None)
    if weights is None:
        raise GroundingMemoryError(f"the model's view attention ({type(view_attn).__name__}) has no "
                                   "attention_weights: memory='model' needs InstructionVisualAttention's")
    return weights(o, e, e_mask)


#: a candidate's least score in a 56 x 56 view path heatmap (softmax over its cells): ~60 x a cell's uniform
#: share, an a priori threshold, not tuned; HETT's own view path and the view path detector both use it
HEATMAP_MIN_SCORE = 0.02


class ModelGrounding:
    """Scores from the network, computed in the policy's network step: the view path's heatmap (softmax
    over its G x G cells) when the model has one, else its view attention (`view_attention_map`)."""

    needs_network = True

    def min_score_for(self, model: Any) -> float:
        """HEATMAP_MIN_SCORE of a view path heatmap, 0.2 of a 7 x 7 attention map (10 x a cell's uniform
        share): a priori thresholds, not tuned."""
        return HEATMAP_MIN_SCORE if getattr(model, "viewpath", None) is not None else 0.2


class DetectorGrounding:
    """Scores from a detector with the rule agent's interface (`for_instruction(text) -> (cue,
    score(observation, alt_agl_m))`): the colour + height detector, or a trained view path's heatmap."""

    needs_network = False

    def __init__(self, detector: Any, min_score: float):
        self.detector = detector
        self.min_score = min_score

    def min_score_for(self, model: Any) -> float:
        return self.min_score

    def for_instruction(self, instruction: str):
        return self.detector.for_instruction(instruction)[1]


def make_grounding(source: str, detector: Any = None):
    """The grounding for `PolicyConfig.memory`: None for "off", `ModelGrounding` for "model", the given
    detector (its `memory_min_score`, else 0.3) for "detector"."""
    if source not in MEMORY_SOURCES:
        raise GroundingMemoryError(f"memory must be one of {', '.join(MEMORY_SOURCES)}, got {source!r}")
    if (detector is not None) != (source == "detector"):
        raise GroundingMemoryError(f"memory {source!r} " + ("takes no detector" if detector is not None else
                                   "needs a detector (rule.ColourDetector, rule.ViewPathDetector)"))
    if source == "off":
        return None
    if source == "model":
        return ModelGrounding()
    return DetectorGrounding(detector, float(getattr(detector, "memory_min_score", 0.3)))
