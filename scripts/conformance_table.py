"""Run the differential scenarios against sim_bridge and PX4 SIH and print the table (markdown).

    python scripts/conformance_table.py [--only NAME,...] [--json OUT] [--write-doc]

PX4 SIH is found as tests/conformance/vehicles.py says ($HETT_UAV_PX4_SIH, else ../shared beside the
repo). Each vehicle is started once; every scenario runs on both; each observed key is a row: match,
deliberate (the reason, from tests/conformance/differential_scenarios.py DELIBERATE) or DIFFERS. Exit 1 if any
row DIFFERS or a deliberate difference has gone away. --write-doc puts the table in docs/sim_bridge.md
between its conformance-table markers (atomically; the rest of the file is kept).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(HERE / "tests" / "conformance"), str(HERE)]

import differential_scenarios as S  # noqa: E402
from vehicles import SPEED, start_px4, start_sim_bridge  # noqa: E402


def _cell(v) -> str:
    s = repr(v) if not isinstance(v, str) else v
    return s.replace("|", "/")


def _write_doc(lines: list[str], summary: str) -> None:
    from hett_uav.io import atomic_write

    doc = HERE / "docs" / "sim_bridge.md"
    text = doc.read_text()
    start, end = "<!-- conformance-table:start -->", "<!-- conformance-table:end -->"
    if start not in text or end not in text:
        raise SystemExit(f"conformance_table: {doc} has no {start} ... {end} markers")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    body = "\n".join([start, *lines, "", summary + ".", end])
    with atomic_write(doc) as f:
        f.write(head + body + tail)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma-separated scenario names (default: all)")
    ap.add_argument("--json", default="", help="also write the rows as JSON to this file")
    ap.add_argument("--write-doc", action="store_true", help="replace the table in docs/sim_bridge.md")
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(S.SCENARIOS)
    unknown = [n for n in names if n not in S.SCENARIOS]
    if unknown:
        print(f"conformance_table: unknown scenario(s) {unknown}; known: {list(S.SCENARIOS)}", file=sys.stderr)
        return 2
    obs: dict[str, dict[str, dict]] = {"sim_bridge": {}, "px4": {}}
    secs: dict[str, dict[str, float]] = {"sim_bridge": {}, "px4": {}}
    for vname, start in (("sim_bridge", start_sim_bridge), ("px4", start_px4)):
        v = start()
        try:
            for n in names:
                t0 = time.monotonic()
                try:
                    obs[vname][n] = S.SCENARIOS[n].run(v)
                except Exception as e:  # a scenario that broke is a row too, not a crash of the table
                    obs[vname][n] = {"(scenario error)": f"{type(e).__name__}: {e}"}
                secs[vname][n] = time.monotonic() - t0
                print(f"# {vname} {n}: {secs[vname][n]:.1f} s", file=sys.stderr)
        finally:
            v.stop()
    rows = []
    for n in names:
        rows += S.compare(obs["sim_bridge"][n], obs["px4"][n], n)
    lines = ["| scenario (client) | observed | sim_bridge | PX4 SIH | verdict |", "|---|---|---|---|---|"]
    for r in rows:
        sc = S.SCENARIOS[r["scenario"]]
        verdict = {"match": "match", "deliberate": f"deliberate: {r['why']}"}.get(r["status"], f"**{r['status']}**")
        lines.append(f"| {sc.name} ({sc.client}) | {_cell(r['key'])} | {_cell(r['sim_bridge'])} | "
                     f"{_cell(r['px4'])} | {verdict} |")
    counts = {s: sum(r["status"] == s for r in rows) for s in ("match", "deliberate", "DIFFERS", "stale deliberate")}
    total = {k: round(sum(secs[k].values()), 1) for k in secs}
    summary = (f"{len(rows)} rows: {counts['match']} match, {counts['deliberate']} deliberate, "
               f"{counts['DIFFERS']} differ, {counts['stale deliberate']} stale; scenario wall time "
               f"{total['sim_bridge']} s on sim_bridge, {total['px4']} s on PX4 SIH (speed {SPEED:g} on both)")
    print("\n".join(lines) + "\n\n" + summary)
    if args.write_doc:
        _write_doc(lines, summary)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, default=repr, indent=1))
    return 1 if counts["DIFFERS"] or counts["stale deliberate"] else 0


if __name__ == "__main__":
    sys.exit(main())
