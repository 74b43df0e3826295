"""The annotation audit: the four error kinds of the HETT authors' Table 1, counted per split.

For each annotation (episode of the original `citynav/` set) it compares three things: the instruction
text, the landmark phrases extracted from it (`cityrefer/processed_descriptions.json`) and the landmark
names of the map (`objects.json`). The instruction's landmark mentions are found by matching token
windows against every landmark name (exactly, or within a small edit distance, a swap of two letters
counting as one edit: a typo). Then, first rule that applies:

- deletion: the instruction mentions no landmark at all (no valid landmark reference);
- missing: it mentions one but no phrase was extracted, or a mentioned landmark got no phrase;
- major: an extracted phrase matches (nearest Levenshtein, as the released code) a landmark the
  instruction does not mention: the agent would be sent to the wrong landmark;
- minor: every phrase matches a mentioned landmark, but a phrase differs from its name, the
  instruction spells a name with a typo, or it has another misspelt word: a rare word (at most 2
  uses in the root's instructions) one edit away from a common one (5 uses or more), not a simple
  suffix variant of it ("cars" / "car"), at least 4 letters long.

Comparisons are case-insensitive, on words (punctuation and a trailing "'s" dropped). Where the root
has `synth_errors.json` (the generator's list of injected errors), precision and recall per kind are
computed against it.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from rapidfuzz import process
from rapidfuzz.distance import OSA, Levenshtein

from hett_uav.citynav.formats import Description, load_descriptions, load_episodes, load_objects
from hett_uav.citynav.layout import SPLITS, DataRoot
from hett_uav.errors import DataRootError, FormatError
from hett_uav.io import write_json

KINDS = ("missing", "minor", "major", "deletion")
SYNTH_ERRORS = "synth_errors.json"
_TOKEN = re.compile(r"[0-9a-z]+(?:['\u2019][0-9a-z]+)*")


def words(text: str) -> list[str]:
    """Lower-case word tokens, a trailing possessive 's dropped."""
    out = []
    for t in _TOKEN.findall(text.casefold()):
        t = t.replace("\u2019", "'")
        if t.endswith("'s"):
            t = t[:-2]
        out.append(t)
    return out


def normalise(text: str) -> str:
    return " ".join(words(text))


def typo_budget(name_norm: str) -> int:
    """Edits a mention may differ by and still count as that name: about one per five letters, 1 to 3."""
    if len(name_norm) <= 3:
        return 0
    return max(1, min(3, len(name_norm) // 5))


def _wordwise(window: str, name_norm: str) -> bool:
    """A typo changes each word only a little: one edit per word of up to 8 letters, two for longer."""
    return all(OSA.distance(a, b) <= (1 if len(b) <= 8 else 2)
               for a, b in zip(window.split(), name_norm.split(), strict=True))


@dataclass
class Mention:
    name: str
    start: int
    end: int  # token span [start, end)
    edits: int


def find_mentions(instruction: str, names: list[str]) -> list[Mention]:
    """Landmark names mentioned in the instruction, exactly or with a typo; nested mentions dropped."""
    toks = words(instruction)
    by_len: dict[int, list[tuple[str, str]]] = {}
    for n in names:
        nn = normalise(n)
        if nn:
            by_len.setdefault(len(nn.split()), []).append((n, nn))
    found: list[Mention] = []
    for k, group in by_len.items():
        if k > len(toks):
            continue
        windows = [" ".join(toks[i:i + k]) for i in range(len(toks) - k + 1)]
        dist = process.cdist(windows, [nn for _, nn in group], scorer=OSA.distance)
        for j, (name, nn) in enumerate(group):
            budget = typo_budget(nn)
            col = dist[:, j]
            for i in range(len(windows)):
                if col[i] == 0 or (col[i] <= budget and windows[i][0] == nn[0] and _wordwise(windows[i], nn)):
                    found.append(Mention(name, i, i + k, int(col[i])))
    # a longer name beats a name nested in it (even when the longer one carries the typo), then fewer edits
    found.sort(key=lambda m: (-(m.end - m.start), m.edits, m.start))
    kept: list[Mention] = []
    for m in found:
        if all(m.end <= o.start or m.start >= o.end for o in kept):
            kept.append(m)
    return sorted(kept, key=lambda m: m.start)


class Vocabulary:
    """Word counts of a corpus of instructions, to tell a misspelt word from a rare real one."""

    def __init__(self, texts, protected=(), rare_max: int = 2, common_min: int = 5, min_len: int = 4):
        self.counts = Counter(w for t in texts for w in words(t))
        self.protected = {w for p in protected for w in words(p)}
        self.rare_max, self.min_len = rare_max, min_len
        self.common = sorted(w for w, c in self.counts.items() if c >= common_min)
        self._memo: dict[str, str | None] = {}

    def correction(self, word: str) -> str | None:
        """The common word this one misspells, or None."""
        if word in self._memo:
            return self._memo[word]
        fix = None
        if (len(word) >= self.min_len and not word.isdigit() and word not in self.protected
                and self.counts.get(word, 0) <= self.rare_max and self.common):
            hit = process.extractOne(word, self.common, scorer=OSA.distance, score_cutoff=1)
            if hit is not None and hit[1] == 1:
                v = hit[0]
                if not (v.startswith(word) or word.startswith(v)):
                    fix = v
        self._memo[word] = fix
        return fix

    def typos(self, text: str) -> list[tuple[str, str]]:
        return [(w, fix) for w in words(text) if (fix := self.correction(w)) is not None]


def nearest_name(phrase: str, names: list[str]) -> tuple[str, int]:
    """The landmark name nearest to phrase (Levenshtein, as the released matcher; no threshold)."""
    best = min(names, key=lambda n: (Levenshtein.distance(phrase, n), n))
    return best, Levenshtein.distance(normalise(phrase), normalise(best))


def classify(instruction: str, phrases: list[str], names: list[str],
             vocab: Vocabulary | None = None) -> tuple[str | None, str]:
    """(kind or None, a short reason) for one annotation; vocab enables the misspelt-word check."""
    mentions = find_mentions(instruction, names)
    if not mentions:
        return "deletion", "the instruction names no landmark of the map"
    phrases = [p for p in phrases if p.strip()]
    if not phrases:
        return "missing", f"the instruction names {mentions[0].name!r} but no landmark was extracted"
    mentioned = {m.name for m in mentions}
    matched = []
    for p in phrases:
        name, d = nearest_name(p, names)
        if name not in mentioned:
            return "major", f"phrase {p!r} matches {name!r}, which the instruction does not name"
        matched.append((p, name, d))
    unmatched = mentioned - {name for _, name, _ in matched}
    if unmatched:
        return "missing", f"no phrase extracted for {sorted(unmatched)[0]!r}"
    for p, name, d in matched:
        if d > 0:
            return "minor", f"phrase {p!r} differs from {name!r} by {d} edit(s)"
    for m in mentions:
        if m.edits > 0:
            return "minor", f"the instruction misspells {m.name!r} ({m.edits} edit(s))"
    if vocab is not None:
        typos = vocab.typos(instruction)
        if typos:
            return "minor", f"misspelt word {typos[0][0]!r} (for {typos[0][1]!r})"
    return None, "consistent"


@dataclass
class AuditReport:
    """Counts per split and kind; per-annotation findings; precision / recall where the truth is known."""

    root: str
    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    totals: dict[str, int] = field(default_factory=dict)
    findings: list[dict] = field(default_factory=list)
    scores: dict[str, dict[str, float]] | None = None

    def to_json(self) -> dict:
        return {"root": self.root, "counts": self.counts, "annotations": self.totals,
                "precision_recall": self.scores, "findings": self.findings}

    def table(self) -> str:
        splits = list(self.counts)
        lines = [f"{'kind':<10}" + "".join(f"{s:>13}" for s in splits)]
        for k in KINDS:
            lines.append(f"{k:<10}" + "".join(f"{self.counts[s][k]:>13}" for s in splits))
        lines.append(f"{'(of)':<10}" + "".join(f"{self.totals[s]:>13}" for s in splits))
        if self.scores is not None:
            lines.append("")
            lines.append(f"against {SYNTH_ERRORS}:  kind        precision   recall   (true / found / injected)")
            for k in KINDS:
                s = self.scores[k]
                lines.append(f"{'':<21}{k:<12}{_pct(s['precision']):>9}{_pct(s['recall']):>9}"
                             f"   ({s['true_positives']} / {s['found']} / {s['injected']})")
        return "\n".join(lines)


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def _load_truth(path: Path) -> set[tuple[str, str, int, int, str]]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(path, None, None, f"not valid JSON: {exc.msg}") from None
    if not isinstance(data, list):
        raise FormatError(path, None, None, "expected a list of injected errors")
    out = set()
    for i, rec in enumerate(data):
        if not isinstance(rec, dict):
            raise FormatError(path, i, None, "expected an object")
        for key in ("split", "map", "object_id", "ann_id", "kind"):
            if key not in rec:
                raise FormatError(path, i, key, "missing")
        if rec["kind"] not in KINDS:
            raise FormatError(path, i, "kind", f"expected one of {', '.join(KINDS)}, got {rec['kind']!r}")
        out.add((rec["split"], rec["map"], int(rec["object_id"]), int(rec["ann_id"]), rec["kind"]))
    return out


def audit(root: str | Path | DataRoot, splits: tuple[str, ...] = SPLITS, refined: bool = False,
          keep_findings: bool = True) -> AuditReport:
    """Audit the annotations of a root (the original set by default) split by split."""
    root = root if isinstance(root, DataRoot) else DataRoot(root)
    root.check()
    objects = load_objects(root.objects_path)
    desc_path = root.descriptions_path
    if refined and (root.path / "processed_citynav" / "processed_descriptions.json").exists():
        desc_path = root.path / "processed_citynav" / "processed_descriptions.json"
    descriptions: dict[str, dict[int, list[Description]]] = load_descriptions(desc_path) if desc_path.exists() else {}
    names_by_map = {m: sorted({o.name for o in objs.values() if o.is_landmark}) for m, objs in objects.items()}
    report = AuditReport(str(root.path))
    found: set[tuple[str, str, int, int, str]] = set()
    present = [s for s in splits if root.episodes_path(s, refined=refined).exists()]
    if not present:
        raise DataRootError(f"{root.path} has no {'refined' if refined else 'original'} episode files")
    loaded = {split: load_episodes(root.episodes_path(split, refined=refined)) for split in present}

    def text_of(ep) -> str:
        if ep.instruction:
            return ep.instruction
        obj = objects.get(ep.map_name, {}).get(ep.object_id)
        if obj is not None and 0 <= ep.description_index < len(obj.descriptions):
            return obj.descriptions[ep.description_index]
        return ""

    all_names = [n for ns in names_by_map.values() for n in ns]
    vocab = Vocabulary((text_of(ep) for eps in loaded.values() for ep in eps), protected=all_names)
    for split in present:
        counts = {k: 0 for k in KINDS}
        eps = loaded[split]
        for ep in eps:
            names = names_by_map.get(ep.map_name, [])
            text = text_of(ep)
            entries = descriptions.get(ep.map_name, {}).get(ep.object_id, [])
            d = entries[ep.description_index] if 0 <= ep.description_index < len(entries) else None
            if names:
                kind, why = classify(text, d.landmarks if d else [], names, vocab)
            else:
                kind, why = "deletion", "the map has no landmarks"
            if kind is None:
                continue
            counts[kind] += 1
            key = (split, ep.map_name, ep.object_id, ep.description_index)
            found.add(key + (kind,))
            if keep_findings:
                report.findings.append({"split": split, "map": ep.map_name, "object_id": ep.object_id,
                                        "ann_id": ep.description_index, "kind": kind, "reason": why})
        report.counts[split] = counts
        report.totals[split] = len(eps)
    truth_path = root.path / SYNTH_ERRORS
    if truth_path.exists():
        truth = {t for t in _load_truth(truth_path) if t[0] in present}
        report.scores = {}
        for k in KINDS:
            t = {x for x in truth if x[4] == k}
            f = {x for x in found if x[4] == k}
            tp = len(t & f)
            report.scores[k] = {"precision": tp / len(f) if f else None, "recall": tp / len(t) if t else None,
                                "true_positives": tp, "found": len(f), "injected": len(t)}
    return report


def write_report(path: str | Path, report: AuditReport) -> None:
    write_json(path, report.to_json(), indent=1)
