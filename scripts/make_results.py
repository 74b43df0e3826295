#!/usr/bin/env python3
"""Generate docs/results.md from evaluation JSON files (`hett-uav eval --json`).

    python scripts/make_results.py --evals runs/evals --out docs/results.md

Files are named `{row}.{split}.json`; rows:
  main table      random, human, seq2seq, cma, mgp, hett (the shipped default), oracle (refined annotations)
  ablations       trained by scripts/train_default.sh with one change each (scripts/run_ablations.sh); the
                  full-HETT row of each table is the shipped default, `hett`:
  components      abl_s1_g0 (one stage, no history), abl_g0 (two-stage, no history),
                  abl_s1 (one stage, history), hett (both)
  grid size       abl_g0, abl_g3, hett (5 x 5), abl_g7
  annotations     abl_original / hett (trained and evaluated on original / refined), mgp_original / mgp
The paper's numbers (real CityNav, `hett-paper.tex` tables) are printed beside ours for reference only:
the built-in city is a different, smaller world, so only the orderings are comparable.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SPLITS = ("val_seen", "val_unseen", "test_unseen")
SPLIT_TITLES = {"val_seen": "Val seen", "val_unseen": "Val unseen", "test_unseen": "Test unseen"}
MAIN_ROWS = (("random", "Random"), ("human", "Human"), ("seq2seq", "Seq2Seq"), ("cma", "CMA"), ("mgp", "MGP"),
             ("hett", "HETT* (shipped default)"), ("oracle", "Oracle"))

# Paper: Table "Quantitative results" (NE, SR, OSR, SPL per split); HETT = original annotations, HETT* = refined.
PAPER_MAIN = {
    "random": ((222.3, 0.00, 1.15, 0.00), (223.0, 0.00, 0.90, 0.00), (208.8, 0.00, 1.44, 0.00)),
    "human": ((9.1, 89.31, 96.40, 60.17), (9.4, 88.39, 95.54, 62.66), (9.8, 87.86, 95.29, 57.04)),
    "seq2seq": ((257.1, 1.81, 7.89, 1.58), (317.4, 0.79, 8.82, 0.61), (245.3, 1.50, 8.34, 1.30)),
    "cma": ((240.8, 0.95, 9.42, 0.92), (268.8, 0.65, 7.86, 0.63), (252.6, 0.82, 9.70, 0.79)),
    "mgp": ((53.0, 16.93, 29.90, 14.38), (73.8, 8.35, 17.91, 7.07), (86.1, 10.90, 20.24, 9.94)),
    "hett": ((37.2, 31.09, 51.86, 25.76), (51.3, 19.10, 34.78, 16.70), (40.4, 28.90, 49.56, 23.79)),
}
# Paper: component ablation (refined data), (NE, SR, OSR) on val seen / val unseen.
PAPER_COMPONENTS = {
    "abl_s1_g0": ((39.72, 24.98, 42.59), (56.32, 13.27, 29.11)),
    "abl_g0": ((40.47, 26.19, 48.58), (56.33, 14.68, 34.71)),
    "abl_s1": ((36.38, 29.31, 41.78), (52.99, 15.28, 26.88)),
    "hett": ((37.24, 31.09, 51.86), (51.34, 19.10, 34.78)),
}
COMPONENT_ROWS = (("abl_s1_g0", "-", "-"), ("abl_g0", "yes", "-"), ("abl_s1", "-", "yes"), ("hett", "yes", "yes"))
PAPER_GRID = {
    "abl_g0": ((40.47, 26.19, 48.58), (56.33, 14.68, 34.71)),
    "abl_g3": ((39.92, 27.87, 52.11), (53.98, 18.61, 36.41)),
    "hett": ((37.24, 31.09, 51.86), (51.34, 19.10, 34.78)),
    "abl_g7": ((37.28, 27.45, 41.26), (54.43, 17.87, 32.81)),
}
GRID_ROWS = (("abl_g0", "0 x 0"), ("abl_g3", "3 x 3"), ("hett", "5 x 5"), ("abl_g7", "7 x 7"))
# Paper: dataset refinement ablation for MGP (NE, SR, OSR); HETT rows from the main table.
PAPER_ANNOT = {
    "mgp_original": ((53.0, 16.93, 29.90), (73.8, 8.35, 17.91)),
    "mgp": ((48.1, 19.17, 35.51), (66.5, 10.47, 28.06)),
    "abl_original": ((45.2, 25.16, 48.40), (62.1, 17.48, 25.09)),
    "hett": ((37.2, 31.09, 51.86), (51.3, 19.10, 34.78)),
}
ANNOT_ROWS = (("abl_original", "HETT", "original"), ("hett", "HETT", "refined"),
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
        out[(row, split)] = rep
    return out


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


def main_table(evals) -> list[str]:
    head = "| agent | " + " | ".join(f"{SPLIT_TITLES[s]} NE / SR / OSR / SPL" for s in SPLITS) + " |"
    lines = [head, "|---|" + "---|" * len(SPLITS)]
    for row, title in MAIN_ROWS:
        cells = []
        for i, s in enumerate(SPLITS):
            v = ours(evals, row, s)
            cell = " / ".join([_fmt(v[0])] + [_fmt(x, 2) for x in v[1:]])
            p = PAPER_MAIN.get(row)
            if p is not None:
                cell += f" <br><sub>paper {p[i][0]:.1f} / {p[i][1]:.2f} / {p[i][2]:.2f} / {p[i][3]:.2f}</sub>"
            cells.append(cell)
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return lines


def small_table(evals, rows, paper, first_cols: list[str], label_of) -> list[str]:
    head = ("| " + " | ".join(first_cols) + " | " + " | ".join(f"{SPLIT_TITLES[s]} NE / SR / OSR" for s in SPLITS)
            + " | paper (val seen; val unseen) |")
    lines = [head, "|" + "---|" * (len(first_cols) + len(SPLITS) + 1)]
    for r in rows:
        row = r[0]
        cells = []
        for s in SPLITS:
            v = ours(evals, row, s, ("ne_m", "sr_pct", "osr_pct"))
            cells.append(" / ".join([_fmt(v[0])] + [_fmt(x, 2) for x in v[1:]]))
        p = paper.get(row)
        ptxt = "; ".join(" / ".join(f"{x:.2f}" for x in sp) for sp in p) if p else "–"
        lines.append("| " + " | ".join(label_of(r)) + " | " + " | ".join(cells) + f" | {ptxt} |")
    return lines


DIAG_ROWS = (("hett", "HETT (default)"), ("abl_g0", "no history"), ("abl_g3", "3 x 3 grid"), ("abl_g7", "7 x 7 grid"),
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


def checks(evals) -> list[str]:
    """The claims issue 4 asks to show, each with PASS / FAIL / MISSING from the numbers above."""
    out = []

    def claim(text, ok):
        out.append(f"- {'MISSING' if ok is None else ('PASS' if ok else 'FAIL')}: {text}")

    for s in ("val_unseen", "test_unseen"):
        h, m = sr(evals, "hett", s), sr(evals, "mgp", s)
        claim(f"{SPLIT_TITLES[s]}: HETT SR ({_fmt(h, 2)}) >= 2 x MGP SR ({_fmt(m, 2)})",
              None if h is None or m is None else (h >= 2 * m and h > 0))
        others = {b: sr(evals, b, s) for b in ("seq2seq", "cma", "mgp")}
        claim(f"{SPLIT_TITLES[s]}: HETT SR above every other learned baseline "
              f"({', '.join(f'{k} {_fmt(v, 2)}' for k, v in others.items())})",
              None if h is None or any(v is None for v in others.values()) else all(h > v for v in others.values()))
    for s in SPLITS:
        full = sr(evals, "hett", s)
        for row, what in (("abl_g0", "without the history grid"), ("abl_s1", "without the two-stage policy"),
                          ("abl_s1_g0", "without both"), ("abl_g3", "with a 3 x 3 grid"), ("abl_g7", "with a 7 x 7 grid")):
            v = sr(evals, row, s)
            claim(f"{SPLIT_TITLES[s]}: HETT {what} has lower SR ({_fmt(v, 2)} < {_fmt(full, 2)})",
                  None if v is None or full is None else v < full)
        for a, ref_row, orig_row in (("HETT", "hett", "abl_original"), ("MGP", "mgp", "mgp_original")):
            ref, orig = sr(evals, ref_row, s), sr(evals, orig_row, s)
            claim(f"{SPLIT_TITLES[s]}: {a} refined beats original annotations ({_fmt(ref, 2)} > {_fmt(orig, 2)})",
                  None if ref is None or orig is None else ref > orig)
    return out


def provenance(evals) -> list[str]:
    lines = ["| file | agent | split | episodes | checkpoint | episodes/s |", "|---|---|---|---|---|---|"]
    for (row, split), rep in sorted(evals.items()):
        meta = rep.get("meta", {})
        ck = meta.get("checkpoint") or "–"
        lines.append(f"| `{row}.{split}.json` | {rep['agent']} | {split} | {rep['summary']['all']['n']} | "
                     f"`{ck}` | {rep.get('episodes_per_s', 0):.2f} |")
    return lines


def render(evals, source: str) -> str:
    roots = sorted({rep.get("meta", {}).get("data_root", "?") for rep in evals.values()})
    parts = [
        "# Results",
        "",
        f"Generated by `scripts/make_results.py` from the evaluation reports in `{source}` "
        "(do not edit by hand; rerun the script). Metrics are the released CityNav ones: 2-D, success "
        "within 20 m; NE in metres, SR / OSR / SPL in %. Data: " + ", ".join(f"`{r}`" for r in roots) + ".",
        "",
        "Our numbers are on the built-in synthetic city (small models trained on 2 CPU cores, see "
        "`scripts/train_default.sh` and `scripts/run_ablations.sh`); the paper's (in small print) are on the "
        "real CityNav data with the full model on GPUs, for reference only. Our HETT rows are trained and "
        "evaluated on the refined annotations unless marked original, as the paper's HETT*. The full-HETT "
        "row of every ablation table is the shipped default; each ablation row (`abl_*`) is trained by the "
        "same command and recipe (`scripts/train_default.sh`) with one component changed "
        "(`scripts/run_ablations.sh`). The paper reports its ablations on the validation splits only.",
        "",
        "## Main table",
        "",
        *main_table(evals),
        "",
        "## Component ablation (two-stage policy x historical grid map)",
        "",
        *small_table(evals, COMPONENT_ROWS, PAPER_COMPONENTS, ["two-stage", "history"], lambda r: [r[1], r[2]]),
        "",
        "## Grid size of the historical grid map",
        "",
        *small_table(evals, GRID_ROWS, PAPER_GRID, ["S x S"], lambda r: [r[1]]),
        "",
        "## Annotations: original (noisy) vs refined",
        "",
        *small_table(evals, ANNOT_ROWS, PAPER_ANNOT, ["agent", "annotations"], lambda r: [r[1], r[2]]),
        "",
        "## Diagnostics: what the learned parts predict",
        "",
        "Goal err: the median distance from the first predicted goal (landmarks and instruction only) to the "
        "target. Fine heading err: the mean angle between the heading the fine stage commands and the bearing "
        "to the target; 90 degrees is chance. Both come from the per-episode records "
        "(`hett_uav/policy/evaluate.py`, `_diagnostics`).",
        "",
        *diag_table(evals),
        "",
        "## Checks",
        "",
        *checks(evals),
        "",
        "## Reports used",
        "",
        *provenance(evals),
        "",
    ]
    return "\n".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evals", required=True, help="folder of {row}.{split}.json evaluation reports")
    ap.add_argument("--out", default="docs/results.md")
    ap.add_argument("--summaries-to", metavar="DIR",
                    help="also write each report without its per-episode records into DIR (what docs/results/evals keeps)")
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
    with atomic_write(args.out) as f:
        f.write(render(evals, source))
    print(f"wrote {args.out} from {len(evals)} reports")
    return 0


if __name__ == "__main__":
    sys.exit(main())
