#!/usr/bin/env python3
"""Generate docs/results.md from evaluation JSON files (`hett-uav eval --json`).

    python scripts/make_results.py --evals runs/evals --out docs/results.md

Files are named `{row}.{split}.json`; rows:
  main table      random, human, seq2seq, cma, mgp, hett (the shipped default), hett_prev (the default it
                  replaced, when its reports are kept), oracle (refined annotations)
  ablations       trained by scripts/train_default.sh with one change each (scripts/run_ablations.sh); the
                  full-HETT row of each table, `abl_base`, is the default they were trained beside
                  (`--ablation-base ROW`; the shipped default, `hett`, unless it was replaced since):
  components      abl_s1_g0 (one stage, no history), abl_g0 (two-stage, no history),
                  abl_s1 (one stage, history), abl_base (both)
  grid size       abl_g0, abl_g3, abl_base (5 x 5), abl_g7
  annotations     abl_original / abl_base (trained and evaluated on original / refined), mgp_original / mgp
  rule            the training-free colour + height rule agent (`--agent rule`), in the main table
Every SR is printed with its standard error (100 sqrt(p (1 - p) / n)); an ordering check passes only when
the difference is beyond 2 standard errors of the difference: paired on the same episodes where both reports
name them (`paired` below), else from the two SEs as independent samples. A report keeps `paired` (its
episode ids' sha256 and each episode's success, in order) from its per-episode records; `--summaries-to`
keeps it in the slim copies. `--earlier DIR` adds the reports of rows that
were not rerun on the current splits (e.g. the ablations on the v1 city), in their own, labelled sections;
`--probe JSON` adds the view path's heading probe (`scripts/probe_fine_heading.py --encoder viewpath --json`, or
the report `hett-uav train-viewpath` writes beside its checkpoint: the same training and rows).
The paper's numbers (real CityNav, `hett-paper.tex` tables) are printed beside ours for reference only:
the built-in city is a different, smaller world, so only the orderings are comparable.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SPLITS = ("val_seen", "val_unseen", "test_unseen")
SPLIT_TITLES = {"val_seen": "Val seen", "val_unseen": "Val unseen", "test_unseen": "Test unseen"}
MAIN_ROWS = (("random", "Random"), ("human", "Human"), ("seq2seq", "Seq2Seq"), ("cma", "CMA"), ("mgp", "MGP"),
             ("rule", "Rule (colour + height, no training)"), ("viewpath", "View path + the rule's flight (learned)"),
             ("hett", "HETT* (shipped default)"),
             ("hett_s0", "HETT, recipe seed 0 (the previous shipped default; the ablation rows' base)"),
             ("hett_s2", "HETT, recipe seed 2"),
             ("hett_prev", "HETT, an earlier default (view path trained on the 4 training maps)"),
             ("oracle", "Oracle"))
#: which view encoder each row's agent uses
ENCODERS = {"random": "none", "human": "none (demonstrations)", "oracle": "none (the target's position)",
            "seq2seq": "CNN of the baseline", "cma": "CNN of the baseline", "mgp": "MGP's map encoder",
            "rule": "colour + height-above-ground detector (no network)",
            "viewpath": "view path (`policy/viewpath.py`: 112 px RGB + height above ground, token-level FiLM, "
                        "heatmap; the parsed colour cue as input channels when its config has cue_channels), "
                        "trained on CPU by `scripts/probe_fine_heading.py --encoder viewpath` "
                        "(the checkpoint its report names; `hett-uav train-viewpath` runs the same training)",
            "hett": "random frozen Darknet-53 at 0.25 width (7 x 7), the CPU recipe"}
#: HETT's encoder when its checkpoint's model config says view_encoder "viewpath"
HETT_VIEWPATH_ENCODER = ("the view path as HETT's only view encoder (no Darknet): trained on near-target walks by "
                         "`hett-uav train-viewpath` (phase 1 of `scripts/train_default.sh`), frozen in HETT's DAgger "
                         "training; its feature map pooled to 7 x 7 is O_t, its heatmap the fine stage's token (and, "
                         "with the policy's memory `model`, the grounding memory's candidates)")


def encoder_of(evals, row) -> str:
    """The view encoder of a row: HETT rows read it from their checkpoint's model config (in the report)."""
    if row.startswith("hett") or row.startswith("abl_"):
        for s in SPLITS:
            mc = ((evals.get((row, s)) or {}).get("meta") or {}).get("model_config") or {}
            if mc:
                return HETT_VIEWPATH_ENCODER if mc.get("view_encoder") == "viewpath" else ENCODERS["hett"]
    return ENCODERS.get(row, "?")

# Paper: Table "Quantitative results" (NE, SR, OSR, SPL per split); HETT = original annotations, HETT* = refined.
PAPER_MAIN = {
    "random": ((222.3, 0.00, 1.15, 0.00), (223.0, 0.00, 0.90, 0.00), (208.8, 0.00, 1.44, 0.00)),
    "human": ((9.1, 89.31, 96.40, 60.17), (9.4, 88.39, 95.54, 62.66), (9.8, 87.86, 95.29, 57.04)),
    "seq2seq": ((257.1, 1.81, 7.89, 1.58), (317.4, 0.79, 8.82, 0.61), (245.3, 1.50, 8.34, 1.30)),
    "cma": ((240.8, 0.95, 9.42, 0.92), (268.8, 0.65, 7.86, 0.63), (252.6, 0.82, 9.70, 0.79)),
    "mgp": ((53.0, 16.93, 29.90, 14.38), (73.8, 8.35, 17.91, 7.07), (86.1, 10.90, 20.24, 9.94)),
    "hett": ((37.2, 31.09, 51.86, 25.76), (51.3, 19.10, 34.78, 16.70), (40.4, 28.90, 49.56, 23.79)),
}
#: the full-HETT row of the ablation tables: the default the ablation rows were trained beside
ABL_BASE = "abl_base"
# Paper: component ablation (refined data), (NE, SR, OSR) on val seen / val unseen.
PAPER_COMPONENTS = {
    "abl_s1_g0": ((39.72, 24.98, 42.59), (56.32, 13.27, 29.11)),
    "abl_g0": ((40.47, 26.19, 48.58), (56.33, 14.68, 34.71)),
    "abl_s1": ((36.38, 29.31, 41.78), (52.99, 15.28, 26.88)),
    ABL_BASE: ((37.24, 31.09, 51.86), (51.34, 19.10, 34.78)),
}
COMPONENT_ROWS = (("abl_s1_g0", "-", "-"), ("abl_g0", "yes", "-"), ("abl_s1", "-", "yes"), (ABL_BASE, "yes", "yes"))
PAPER_GRID = {
    "abl_g0": ((40.47, 26.19, 48.58), (56.33, 14.68, 34.71)),
    "abl_g3": ((39.92, 27.87, 52.11), (53.98, 18.61, 36.41)),
    ABL_BASE: ((37.24, 31.09, 51.86), (51.34, 19.10, 34.78)),
    "abl_g7": ((37.28, 27.45, 41.26), (54.43, 17.87, 32.81)),
}
GRID_ROWS = (("abl_g0", "0 x 0"), ("abl_g3", "3 x 3"), (ABL_BASE, "5 x 5"), ("abl_g7", "7 x 7"))
# Paper: dataset refinement ablation for MGP (NE, SR, OSR); HETT rows from the main table.
PAPER_ANNOT = {
    "mgp_original": ((53.0, 16.93, 29.90), (73.8, 8.35, 17.91)),
    "mgp": ((48.1, 19.17, 35.51), (66.5, 10.47, 28.06)),
    "abl_original": ((45.2, 25.16, 48.40), (62.1, 17.48, 25.09)),
    ABL_BASE: ((37.2, 31.09, 51.86), (51.3, 19.10, 34.78)),
}
ANNOT_ROWS = (("abl_original", "HETT", "original"), (ABL_BASE, "HETT", "refined"),
              ("mgp_original", "MGP", "original"), ("mgp", "MGP", "refined"))


def load_evals(folder: Path) -> dict[tuple[str, str], dict]:
    """{(row, split): report} from `{row}.{split}.json` files."""
    out = {}
    for path in sorted(folder.glob("*.json")):
        row, _, split = path.stem.rpartition(".")
        if split not in SPLITS or not row:
            continue
        rep = json.loads(path.read_text(encoding="utf-8"))
        if rep.get("kind") != "hett-eval":
            raise SystemExit(f"{path}: not an evaluation report")
        if rep.get("episodes"):  # summaries from the records, with the fields of the current code
            from hett_uav.citynav.metrics import summarise
            from hett_uav.policy.evaluate import agent_diagnostics

            rep["summary"] = summarise(rep["episodes"], agent_diagnostics)
            rep["paired"] = paired_record(rep["episodes"])
        out[(row, split)] = rep
    return out


def paired_record(episodes) -> dict:
    """What a paired comparison needs of a report: the sha256 of its episode ids (in order) and '0'/'1' for
    each episode's success."""
    import hashlib

    ids = "\n".join(str(e["episode_id"]) for e in episodes)
    return {"episode_ids_sha256": hashlib.sha256(ids.encode()).hexdigest(),
            "successes": "".join("1" if e["success"] else "0" for e in episodes)}


def paired_difference(evals, hi_row, lo_row, split):
    """(SR(hi) - SR(lo), its standard error), both in points, paired on the same episodes: None unless both
    reports keep `paired` records of the same episodes in the same order."""
    a, b = (evals.get((r, split), {}).get("paired") for r in (hi_row, lo_row))
    if not a or not b or a["episode_ids_sha256"] != b["episode_ids_sha256"]:
        return None
    from hett_uav.citynav.metrics import standard_error_pct

    d = [int(x) - int(y) for x, y in zip(a["successes"], b["successes"], strict=True)]
    if len(d) < 2:
        return None
    return 100.0 * sum(d) / len(d), standard_error_pct(d)  # the SE every SR of the tables has


def with_ablation_base(evals, base_row: str = "hett") -> dict:
    """`evals` with the ablation tables' full row, `abl_base`: the reports of `base_row` (the default the
    ablation rows were trained beside; the shipped one, `hett`, unless it has been replaced since)."""
    return {**evals, **{(ABL_BASE, s): rep for (r, s), rep in evals.items() if r == base_row}}


def _fmt(v, digits=1) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def ours(evals, row, split, keys=("ne_m", "sr_pct", "osr_pct", "spl_pct")):
    rep = evals.get((row, split))
    if rep is None:
        return [None] * len(keys)
    s = rep["summary"]["all"]
    return [s.get(k) for k in keys]


def sr(evals, row, split):
    return ours(evals, row, split, ("sr_pct",))[0]


def sr_se(evals, row, split):
    """(SR %, its standard error in points); the SE from SR and n for reports that predate it."""
    rep = evals.get((row, split))
    if rep is None:
        return None, None
    s = rep["summary"]["all"]
    se = s.get("sr_se_pct")
    if se is None and s.get("n"):
        p = s["sr_pct"] / 100.0
        se = 100.0 * (p * (1 - p) / s["n"]) ** 0.5
    return s["sr_pct"], se


def _sr_cell(evals, row, split) -> str:
    v, se = sr_se(evals, row, split)
    return "–" if v is None else f"{v:.2f} ± {se:.2f}"


def main_table(evals) -> list[str]:
    head = "| agent | " + " | ".join(f"{SPLIT_TITLES[s]} NE / SR ± SE / OSR / SPL (n)" for s in SPLITS) + " |"
    lines = [head, "|---|" + "---|" * len(SPLITS)]
    for row, title in MAIN_ROWS:
        if not any((row, s) in evals for s in SPLITS):
            continue
        cells = []
        for i, s in enumerate(SPLITS):
            v = ours(evals, row, s, ("ne_m", "osr_pct", "spl_pct", "n"))
            cell = (f"{_fmt(v[0])} / {_sr_cell(evals, row, s)} / {_fmt(v[1], 2)} / {_fmt(v[2], 2)}"
                    + (f" ({v[3]})" if v[3] else ""))
            p = PAPER_MAIN.get(row)
            if p is not None:
                cell += f" <br><sub>paper {p[i][0]:.1f} / {p[i][1]:.2f} / {p[i][2]:.2f} / {p[i][3]:.2f}</sub>"
            cells.append(cell)
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return lines


def encoder_table(evals) -> list[str]:
    lines = ["| row | view encoder |", "|---|---|"]
    for row, title in MAIN_ROWS:
        if any((row, s) in evals for s in SPLITS):
            lines.append(f"| {title} | {encoder_of(evals, row)} |")
    return lines


def end_table(evals) -> list[str]:
    """How the episodes ended: the agent's stop / the step limit / leaving the map, and the share of the
    successful episodes that ended by the agent's stop (needs per-episode records: `*_stop_of_success`)."""
    lines = ["| agent | " + " | ".join(f"{SPLIT_TITLES[s]} stop / step limit (off the map at the end)" for s in SPLITS)
             + " |",
             "|---|" + "---|" * len(SPLITS)]
    for row, title in MAIN_ROWS:
        cells, any_row = [], False
        for s in SPLITS:
            ends = ours(evals, row, s, ("end_reasons",))[0]
            if ends:
                any_row = True
                srn = round(ours(evals, row, s, ("sr_pct",))[0] * ours(evals, row, s, ("n",))[0] / 100)
                by_stop = (f"; successes by stop {ends['successes_by_stop']} of {srn}"
                           if "successes_by_stop" in ends else "")
                off = ends.get("off_map_at_end", ends.get("left_map", 0))
                cells.append(f"{ends['stop']} / {ends['step_limit']} ({off}){by_stop}")
            else:
                cells.append("–")
        if any_row:
            lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return lines


def small_table(evals, rows, paper, first_cols: list[str], label_of) -> list[str]:
    head = ("| " + " | ".join(first_cols) + " | " + " | ".join(f"{SPLIT_TITLES[s]} NE / SR ± SE / OSR" for s in SPLITS)
            + " | paper (val seen; val unseen) |")
    lines = [head, "|" + "---|" * (len(first_cols) + len(SPLITS) + 1)]
    for r in rows:
        row = r[0]
        cells = []
        for s in SPLITS:
            v = ours(evals, row, s, ("ne_m", "osr_pct"))
            cells.append(f"{_fmt(v[0])} / {_sr_cell(evals, row, s)} / {_fmt(v[1], 2)}")
        p = paper.get(row)
        ptxt = "; ".join(" / ".join(f"{x:.2f}" for x in sp) for sp in p) if p else "–"
        lines.append("| " + " | ".join(label_of(r)) + " | " + " | ".join(cells) + f" | {ptxt} |")
    return lines


DIAG_ROWS = (("hett", "HETT (default)"), ("hett_s0", "HETT, recipe seed 0"), ("hett_s2", "HETT, recipe seed 2"),
             ("hett_prev", "HETT (earlier default)"), ("rule", "rule agent"),
             ("viewpath", "view path agent"),
             ("abl_g0", "no history"), ("abl_g3", "3 x 3 grid"), ("abl_g7", "7 x 7 grid"),
             ("abl_s1", "one stage"), ("abl_s1_g0", "one stage, no history"), ("abl_original", "original annotations"),
             ("mgp", "MGP"))


def diag_table(evals) -> list[str]:
    """First-goal error and fine-stage heading error (evaluate._diagnostics) per row and split."""
    head = ("| row | " + " | ".join(f"{SPLIT_TITLES[s]} goal err (m) / fine heading err (deg)" for s in SPLITS) + " |")
    lines = [head, "|---|" + "---|" * len(SPLITS)]
    for row, title in DIAG_ROWS:
        if not any((row, s) in evals for s in SPLITS):
            continue
        cells = []
        for s in SPLITS:
            g, h = ours(evals, row, s, ("goal_err_m", "fine_heading_err_deg"))
            cells.append(f"{_fmt(g)} / {_fmt(h, 0)}")
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return lines


def beyond_2se(evals, hi_row, lo_row, split, hi_factor: float = 1.0):
    """True when SR(hi_row) - hi_factor x SR(lo_row) exceeds 2 standard errors of that difference: paired on
    the same episodes where both reports name them (hi_factor 1), else as independent samples; None when a
    report is missing."""
    a, sa = sr_se(evals, hi_row, split)
    b, sb = sr_se(evals, lo_row, split)
    if a is None or b is None:
        return None
    paired = paired_difference(evals, hi_row, lo_row, split) if hi_factor == 1.0 else None
    if paired is not None:
        return paired[0] > 2.0 * paired[1]
    return a - hi_factor * b > 2.0 * (sa ** 2 + (hi_factor * sb) ** 2) ** 0.5


def _vs(evals, hi_row, lo_row, split) -> str:
    """'A vs B' of two rows' SR cells, with the paired difference where the reports allow one."""
    cells = f"{_sr_cell(evals, hi_row, split)} vs {_sr_cell(evals, lo_row, split)}"
    return cells + _paired(evals, hi_row, lo_row, split)


def _paired(evals, hi_row, lo_row, split) -> str:
    """'; paired difference +d ± se' (hi_row - lo_row on the same episodes), or '' where no pairing is known."""
    paired = paired_difference(evals, hi_row, lo_row, split)
    return "" if paired is None else f"; paired difference {_diff_cell(paired)}"


def _diff_cell(paired) -> str:
    """'+d ± se' of a `paired_difference`, '–' for None."""
    return "–" if paired is None else f"{paired[0]:+.2f} ± {paired[1]:.2f}"


def _claim(out, text, ok):
    out.append(f"- {'MISSING' if ok is None else ('PASS' if ok else 'FAIL')}: {text}")


def checks(evals) -> list[str]:
    """The orderings the paper reports, each PASS only beyond 2 standard errors (MISSING: no report)."""
    out = []

    def claim(text, ok):
        _claim(out, text, ok)

    for s in ("val_unseen", "test_unseen"):
        claim(f"{SPLIT_TITLES[s]}: HETT SR ({_sr_cell(evals, 'hett', s)}) >= 2 x MGP SR ({_sr_cell(evals, 'mgp', s)}) "
              "beyond 2 SE", beyond_2se(evals, "hett", "mgp", s, 2.0))
        for b in ("seq2seq", "cma", "mgp"):
            claim(f"{SPLIT_TITLES[s]}: HETT SR above {b} ({_vs(evals, 'hett', b, s)})", beyond_2se(evals, "hett", b, s))
    for s in SPLITS:
        for row, what in (("abl_g0", "without the history grid"), ("abl_s1", "without the two-stage policy"),
                          ("abl_s1_g0", "without both"), ("abl_g3", "with a 3 x 3 grid"),
                          ("abl_g7", "with a 7 x 7 grid")):
            claim(f"{SPLIT_TITLES[s]}: HETT {what} has lower SR ({_sr_cell(evals, row, s)} vs "
                  f"{_sr_cell(evals, ABL_BASE, s)}{_paired(evals, ABL_BASE, row, s)})",
                  beyond_2se(evals, ABL_BASE, row, s))
        for a, ref_row, orig_row in (("HETT", ABL_BASE, "abl_original"), ("MGP", "mgp", "mgp_original")):
            claim(f"{SPLIT_TITLES[s]}: {a} refined beats original annotations ({_vs(evals, ref_row, orig_row, s)})",
                  beyond_2se(evals, ref_row, orig_row, s))
    return out


def issue10_checks(evals, earlier, probe) -> list[str]:
    """Issue 10's Show items that these reports can decide, with the measured numbers."""
    out = []
    for s in ("val_unseen", "test_unseen"):
        ns = [rep["summary"]["all"]["n"] for (r, sp), rep in evals.items()
              if sp == s and rep.get("meta", {}).get("refined", True)]  # the refined splits, as issue 10 counts
        n = max(ns) if ns else None
        _claim(out, f"{SPLIT_TITLES[s]} has >= 1,000 episodes ({n})", None if n is None else n >= 1000)
    h, _ = sr_se(evals, "hett", "test_unseen")
    _claim(out, f"Test unseen: shipped HETT SR >= 44 % ({_sr_cell(evals, 'hett', 'test_unseen')})",
           None if h is None else h >= 44.0)
    _claim(out, f"Test unseen: shipped HETT above the rule agent ({_vs(evals, 'hett', 'rule', 'test_unseen')})",
           beyond_2se(evals, "hett", "rule", "test_unseen"))
    m, m_se = sr_se(evals, "mgp", "test_unseen")
    if m is None or h is None:
        _claim(out, "Test unseen: shipped HETT >= 2.65 x MGP beyond 2 SE (MGP not rerun on these splits)", None)
    else:
        ratio = "–" if m == 0 else f"{h / m:.2f}"
        _claim(out, f"Test unseen: shipped HETT >= 2.65 x MGP beyond 2 SE ({_sr_cell(evals, 'hett', 'test_unseen')} "
                    f"vs 2.65 x {_sr_cell(evals, 'mgp', 'test_unseen')} = {2.65 * m:.2f} ± {2.65 * m_se:.2f}; "
                    f"ratio {ratio})", beyond_2se(evals, "hett", "mgp", "test_unseen", 2.65))
    for b, title in (("seq2seq", "Seq2Seq"), ("cma", "CMA")):
        _claim(out, f"Test unseen: shipped HETT above {title} beyond 2 SE ({_vs(evals, 'hett', b, 'test_unseen')})",
               beyond_2se(evals, "hett", b, "test_unseen"))
    for row, title in (("hett", "shipped HETT"), ("rule", "rule agent")):
        for s in ("val_unseen", "test_unseen"):
            rep = evals.get((row, s))
            ends = rep["summary"]["all"].get("end_reasons") if rep else None
            srp = rep["summary"]["all"].get("sr_pct") if rep else None
            if ends is None or srp is None:
                _claim(out, f"{SPLIT_TITLES[s]}: most successful episodes of the {title} end by its stop", None)
                continue
            n = rep["summary"]["all"]["n"]
            wins = round(srp * n / 100)
            by_stop = ends.get("successes_by_stop")
            _claim(out, f"{SPLIT_TITLES[s]}: most successful episodes of the {title} end by its stop "
                        f"({by_stop} of {wins}; of all {n}: stop {ends['stop']}, step limit {ends['step_limit']}, "
                        f"off the map at the end {ends.get('off_map_at_end', '?')})",
                   None if by_stop is None else by_stop > wins / 2)
    if probe:
        last = probe["rounds"][-1]
        for s in ("val_unseen", "test_unseen"):
            v = last.get(f"{s}_deg")
            _claim(out, f"View path probe, {s} walks: mean heading error <= 45 deg ({_deg(last, s + '_deg')} deg; "
                        f">= 8 m from the target {_deg(last, s + '_far_deg')})", None if v is None else v <= 45.0)
            seen = last.get("val_seen_deg")
            _claim(out, f"View path probe, {s} within 10 deg of seen maps ({_fmt(v)} vs val_seen {_fmt(seen)} deg)",
                   None if v is None or seen is None else v - seen <= 10.0)
            r = (probe.get("rule") or {}).get(f"{s}_deg")
            if r is not None:
                _claim(out, f"View path probe, {s} walks: below the rule's error on the same walks "
                            f"({_deg(last, s + '_deg')} vs {_deg(probe['rule'], s + '_deg')} deg)",
                       None if v is None else v < r)
    return out


def _deg(row: dict, key: str) -> str:
    """row[key] in degrees, with its standard error (key's `_se_deg`) where the report has one."""
    v = row.get(key)
    if v is None:
        return "–"
    se = row.get(key[: -len("_deg")] + "_se_deg")
    return f"{v:.1f}" + ("" if se is None else f" ± {se:.1f}")


def probe_table(probe) -> list[str]:
    cols = [k[:-4] for k in probe["rounds"][0] if k.endswith("_deg") and not k.endswith(("_far_deg", "_se_deg"))]
    lines = ["| steps | " + " | ".join(f"{c} (>= 8 m)" for c in cols) + " | seconds |",
             "|---|" + "---|" * (len(cols) + 1)]
    for r in probe["rounds"]:
        steps = "?" if r["steps"] is None else r["steps"]
        lines.append(f"| {steps} | " + " | ".join(f"{_deg(r, c + '_deg')} ({_deg(r, c + '_far_deg')})" for c in cols)
                     + f" | {r.get('seconds', 0):.0f} |")
    rule = probe.get("rule") or {}
    if rule:
        lines.append("| rule, same walks (no training) | " + " | ".join(
            f"{_deg(rule, c + '_deg')} ({_deg(rule, c + '_far_deg')})" if c + "_deg" in rule else "–" for c in cols)
            + " | – |")
    return lines


def provenance(evals, folder: str = "", header: bool = True) -> list[str]:
    lines = (["| file | agent | split | episodes | checkpoint | episodes/s |", "|---|---|---|---|---|---|"]
             if header else [])
    for (row, split), rep in sorted(evals.items()):
        meta = rep.get("meta", {})
        ck = meta.get("checkpoint") or "–"
        lines.append(f"| `{folder}{row}.{split}.json` | {rep['agent']} | {split} | {rep['summary']['all']['n']} | "
                     f"`{ck}` | {rep.get('episodes_per_s', 0):.2f} |")
    return lines


def _roots(evals) -> str:
    return ", ".join(f"`{r}`" for r in sorted({rep.get("meta", {}).get("data_root", "?") for rep in evals.values()}))


def _counts(evals) -> str:
    n = {s: sorted({rep["summary"]["all"]["n"] for (r, sp), rep in evals.items() if sp == s}) for s in SPLITS}
    return ", ".join(f"{SPLIT_TITLES[s]} {'/'.join(str(v) for v in n[s]) or '–'}" for s in SPLITS)


def ablation_sections(evals, base_row: str = "hett") -> list[str]:
    evals = with_ablation_base(evals, base_row)
    return [
        "### Component ablation (two-stage policy x historical grid map)",
        "",
        *small_table(evals, COMPONENT_ROWS, PAPER_COMPONENTS, ["two-stage", "history"], lambda r: [r[1], r[2]]),
        "",
        "### Grid size of the historical grid map",
        "",
        *small_table(evals, GRID_ROWS, PAPER_GRID, ["S x S"], lambda r: [r[1]]),
        "",
        "### Annotations: original (noisy) vs refined",
        "",
        *small_table(evals, ANNOT_ROWS, PAPER_ANNOT, ["agent", "annotations"], lambda r: [r[1], r[2]]),
        "",
        "### Diagnostics: what the learned parts predict",
        "",
        "Goal err: the median distance from the first predicted goal (landmarks and instruction only) to the "
        "target. Fine heading err: the mean angle between the heading the fine stage commands and the bearing "
        "to the target; 90 degrees is chance. Both come from the per-episode records "
        "(`hett_uav/policy/evaluate.py`, `_diagnostics`).",
        "",
        *diag_table(evals),
        "",
        "### Checks (each ordering must hold beyond 2 standard errors)",
        "",
        *checks(evals),
        "",
    ]


def _seed_of(evals, row) -> int | None:
    for sp in SPLITS:
        tc = ((evals.get((row, sp)) or {}).get("meta") or {}).get("train_config") or {}
        if "seed" in tc:
            return tc["seed"]
    return None


def seed_rows(evals) -> list[tuple[int, str, str]]:
    """(seed, default-recipe row, no-history row) for every phase-2 seed with both: the default recipe's rows
    are `hett` (shipped) and `hett_s*`, its no-history rows `abl_g0` and `abl_g0_s*`, paired by the training
    seed their checkpoints record."""
    rows = {r for r, _ in evals}
    full = {_seed_of(evals, r): r for r in sorted(rows) if r == "hett" or r.startswith("hett_s")}
    g0 = {_seed_of(evals, r): r for r in sorted(rows) if r == "abl_g0" or r.startswith("abl_g0_s")}
    return [(k, full[k], g0[k]) for k in sorted(set(full) & set(g0)) if k is not None]


def seed_section(evals) -> list[str]:
    """The history ablation over phase-2 seeds: each seed's pair (paired differences), their mean, and the
    standard error of that mean over seeds (which holds the run-to-run spread a single pair cannot show)."""
    import statistics

    pairs = seed_rows(evals)
    if len(pairs) < 2:
        return []
    unseen = ("val_unseen", "test_unseen")
    lines = ["| seed | rows | " + " | ".join(f"{SPLIT_TITLES[s]}: 5 x 5 / no history / paired difference / "
                                                "5 x 5 - rule" for s in unseen) + " |",
             "|---|---|" + "---|" * len(unseen)]
    diffs = {s: [] for s in unseen}
    vs_rule = {s: [] for s in unseen}
    for k, hi, lo in pairs:
        cells = []
        for s in unseen:
            d = paired_difference(evals, hi, lo, s)
            r = paired_difference(evals, hi, "rule", s)
            if d is not None:
                diffs[s].append(d[0])
            if r is not None:
                vs_rule[s].append(r[0])
            cells.append(f"{_sr_cell(evals, hi, s)} / {_sr_cell(evals, lo, s)} / {_diff_cell(d)} / {_diff_cell(r)}")
        lines.append(f"| {k} | `{hi}`, `{lo}` | " + " | ".join(cells) + " |")
    out = ["### The history ablation over phase-2 seeds", "",
           "The default recipe (5 x 5 grid) and its no-history row (0 x 0), each trained by "
           "`scripts/train_default.sh` with the same view path and `SEED=k` for phase 2 and 3; paired on the "
           "same episodes. The check: the mean over seeds of the paired difference beyond 2 standard errors of "
           "that mean, the SE taken over the seeds' differences (it holds both the episode sampling and the "
           "training runs' spread; with few seeds it is itself uncertain).", "", *lines, ""]
    for what, table in (("HETT without the history grid has lower SR", diffs),
                        ("the default recipe is above the rule agent", vs_rule)):
        for s in unseen:
            d = table[s]
            if len(d) < 2:
                continue
            mean, se = statistics.mean(d), statistics.stdev(d) / len(d) ** 0.5
            _claim(out, f"{SPLIT_TITLES[s]}: over {len(d)} seeds, {what} (mean paired difference {mean:+.2f} ± "
                        f"{se:.2f} over seeds)", mean > 2.0 * se)
    return out + [""]


def render(evals, source: str, earlier: dict | None = None, earlier_source: str = "",
           probe: dict | None = None, notes: str = "", ablation_base: str = "hett") -> str:
    earlier = earlier or {}
    parts = [
        "# Results",
        "",
        f"Generated by `scripts/make_results.py` from the evaluation reports in `{source}` "
        + (f"and `{earlier_source}` " if earlier else "")
        + "(do not edit by hand; rerun the script). Metrics are the released CityNav ones: 2-D, success "
        "within 20 m; NE in metres, SR / OSR / SPL in %; every SR with its standard error "
        "(100 sqrt(p (1 - p) / n)). Data: " + _roots(evals) + f" (episodes: {_counts(evals)}).",
        "",
        "Our numbers are on the built-in synthetic city (small models trained on 2 CPU cores, see "
        "`scripts/train_default.sh` and `scripts/run_ablations.sh`); the paper's (in small print) are on the "
        "real CityNav data with the full model on GPUs, for reference only. Our HETT rows are trained and "
        "evaluated on the refined annotations unless marked original, as the paper's HETT*. The full-HETT "
        "row of every ablation table is " + ("the shipped default" if ablation_base == "hett" else
                                             f"the default the ablation rows were trained beside (`{ablation_base}`"
                                             ", not the shipped one: they were not retrained for it)")
        + "; each ablation row (`abl_*`) is trained by the "
        "same command and recipe (`scripts/train_default.sh`) with one component changed "
        "(`scripts/run_ablations.sh`). The paper reports its ablations on the validation splits only.",
        "",
        "## Main table",
        "",
        *main_table(evals),
        "",
        "View encoder of each row:",
        "",
        *encoder_table(evals),
        "",
        "## How the episodes ended",
        "",
        "The agent's own stop (HETT: progress head above its threshold; rule: after its detection) or the step "
        "limit (20 moves for HETT and the rule agent); in brackets the episodes whose last pose is off the map "
        "(the released evaluators, and `hett-uav eval`, do not end an episode there; `CityNavEnv` can), and "
        "how many of the successful episodes ended by the agent's stop.",
        "",
        *end_table(evals),
        "",
    ]
    parts += ["## Diagnostics: what the agents predict", "",
              "Goal err: the median distance from the first predicted goal to the target. Fine heading err: "
              "the mean angle between the heading the fine stage (HETT) or the blob step (rule, view path) "
              "commands and the bearing to the target; 90 degrees is chance (`evaluate._diagnostics`).", "",
              *diag_table(evals), ""]
    if any(r.startswith("abl_") or r == "mgp_original" for r, _ in evals):
        parts += ["## Ablations", "", *ablation_sections(evals, ablation_base), *seed_section(evals)]
    if probe:
        ckpt = probe.get("args", {}).get("checkpoint")
        heldout = probe.get("args", {}).get("heldout")
        what = (f"`hett-uav train-viewpath --eval {ckpt} --rule --heldout {heldout}`: the trained view path in "
                f"`{ckpt}`, measured on one seeded walk for each of up to {heldout} episodes of every held-out split "
                "(walks per split: " + ", ".join(f"{k} {v // 8}" for k, v in probe.get("views", {}).items()
                                                  if k != "train") + "; no training; steps `?` where the file "
                "does not record them), "
                if ckpt else
                "`scripts/probe_fine_heading.py --encoder viewpath` (`hett_uav/policy/viewpath.py`, trained by "
                "`viewpath_train.train_view_path` as `hett-uav train-viewpath` trains it): ")
        parts += ["## The view path's heading probe", "",
                  what + "mean "
                  "heading error (degrees; 90 = chance) of the turn to the heatmap's best cell on near-target "
                  "walks (`train.near_target_walk`), trained on walks of train_seen; val_seen walks are seen maps "
                  "with held-out targets. In brackets: states >= 8 m from the target. The rule row: the "
                  "training-free colour + height rule's turn to the blob it would fly to, on the same held-out "
                  "walks (90 degrees where it finds none). ± is the standard error of the mean over walks (a "
                  "walk's 8 states are not independent; `viewpath_train.clustered_se`), where the report has it. "
                  "Args: "
                  + ", ".join(f"{k}={v}" for k, v in probe.get("args", {}).items()
                              if k in ("walks", "steps", "batch", "lr", "heldout", "seed", "cue", "cue_channels",
                                       "channels", "label_sigma", "cosine", "one_cycle", "flip")) + ".", "",
                  *probe_table(probe), ""]
    parts += ["## Issue 10: what is shown", "", *issue10_checks(evals, earlier, probe), ""]
    if notes:
        parts += [notes.strip(), ""]
    if earlier:
        rows_then = sorted({r for r, _ in earlier})
        rerun = [r for r in rows_then if any((r, s) in evals for s in SPLITS)]
        not_rerun = [r for r in rows_then if r not in rerun]
        parts += [
            "## Earlier evaluations (the earlier, smaller splits)",
            "",
            "These reports are on " + _roots(earlier) + f" (episodes: {_counts(earlier)}), whose val/test unseen "
            "splits were 183 / 322 episodes (SR standard error about 3 / 2.5 points). "
            + (f"Evaluated again on the current splits (above): {', '.join(rerun)}. " if rerun else "")
            + (f"Not rerun: {', '.join(not_rerun)}; their checkpoints were not kept, and retraining them by the "
               "recipe did not fit. " if not_rerun else "")
            + "Compare them with the main table only loosely: the unseen splits differ.",
            "",
            *main_table(earlier),
            "",
            *ablation_sections(earlier),
        ]
    parts += ["## Reports used", "", *provenance(evals, f"{source}/"),
              *provenance(earlier, f"{earlier_source}/", header=False), ""]
    return "\n".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evals", required=True, help="folder of {row}.{split}.json evaluation reports")
    ap.add_argument("--out", default="docs/results.md")
    ap.add_argument("--earlier", metavar="DIR", help="reports of rows not rerun on the current splits")
    ap.add_argument("--probe", metavar="JSON",
                    help="the view path probe's --json output, or the .json report of `hett-uav train-viewpath`")
    ap.add_argument("--probe-rule", metavar="JSON",
                    help="the rule's errors on the probe's walks (`probe_fine_heading.py --encoder viewpath "
                         "--rule-only --json`), when the --probe JSON has none")
    ap.add_argument("--ablation-base", metavar="ROW", default="hett",
                    help="the row whose reports are the ablation tables' full HETT: the default the ablation rows "
                         "were trained beside (default: the shipped one, hett)")
    ap.add_argument("--notes", metavar="MD", help="a markdown file appended after the issue 10 checks")
    ap.add_argument("--summaries-to", metavar="DIR",
                    help="also write each report without its per-episode records into DIR "
                         "(what docs/results/evals keeps)")
    args = ap.parse_args(argv)
    folder = Path(args.evals)
    if not folder.is_dir():
        print(f"make_results: {folder} is not a folder", file=sys.stderr)
        return 2
    evals = load_evals(folder)
    if not evals:
        print(f"make_results: no {{row}}.{{split}}.json reports in {folder}", file=sys.stderr)
        return 2
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from hett_uav.io import atomic_write

    source = args.evals
    if args.summaries_to:
        from hett_uav.io import write_json

        out_dir = Path(args.summaries_to)
        out_dir.mkdir(parents=True, exist_ok=True)
        for (row, split), rep in sorted(evals.items()):
            slim = {k: v for k, v in rep.items() if k != "episodes"}
            if "episodes" in rep:
                slim["episodes_stripped"] = len(rep["episodes"])
            write_json(out_dir / f"{row}.{split}.json", slim, indent=1)
        source = args.summaries_to
    earlier = load_evals(Path(args.earlier)) if args.earlier else {}
    probe = json.loads(Path(args.probe).read_text(encoding="utf-8")) if args.probe else None
    if probe is not None and args.probe_rule and not probe.get("rule"):
        probe["rule"] = json.loads(Path(args.probe_rule).read_text(encoding="utf-8")).get("rule", {})
    notes = Path(args.notes).read_text(encoding="utf-8") if args.notes else ""
    with atomic_write(args.out) as f:
        f.write(render(evals, source, earlier, args.earlier or "", probe, notes, args.ablation_base))
    print(f"wrote {args.out} from {len(evals)} reports")
    return 0


if __name__ == "__main__":
    sys.exit(main())
