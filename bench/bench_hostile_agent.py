"""Attacks on the agent's link and process, and what they did: the figures of docs/onboard.md's reliability
table (issue 12). Each attack is the scenario the tests make (tests/reliability/hostile.py): a `hett-uav sim`
vehicle on its own, the agent (`hett-uav fly --connect`, scripted policy) in another process, a ground station
on the GCS port; attackers are local processes on 127.0.0.1 with OS-chosen ports.

    python bench/bench_hostile_agent.py [--repeat 2] [--only forged,flood_5000]

Figures (per attack: the median, min and max over the runs, and the flight outcomes):
  forged        the forged far-future signed HEARTBEAT mid-flight: longest gap in position telemetry (sim s)
  flood_N       N one-byte datagrams from distinct source ports: the lowest setpoint rate in any 1 s (Hz, sim)
  churn         100 camera connects/s while the agent flies: frames the agent and a watcher asked for but lost
  sigint        SIGINT mid-step: sim seconds to the vehicle's Hold; the agent's exit (wall s) after the signal
  sim_killed    kill -9 of the simulator fly started: wall seconds until the agent says so
  wrong_camera  --camera on a port nobody serves: exit code (2 = refused before arming), armed or not
"""

from __future__ import annotations

import argparse
import math
import secrets
import tempfile
from pathlib import Path

from _common import median_min_max, reliability_modules, repeat_on_rigs

#: the signing key the `forged` attack's vehicle is started with, in its work folder
KEY_FILE = "mavlink.key"


def _attacks(H, harness):
    """name -> (rig options or None for no rig, run(rig, work) -> (figure, unit, outcome, note))."""
    def flood(n):
        def run(rig, work):
            r = H.datagram_flood(rig, n)
            return (r["setpoint_min_rate_hz"], "Hz min", _outcome(r),
                    f"{r['flood']['distinct_ports']} ports in {r['flood_wall_s']:.2f} s wall; "
                    f"strangers heard {r['strangers_heard']}")
        return run

    def churn(rig, work):
        r = H.camera_churn(rig)
        lost = r["capture_failures"] + len(r["camera_holds"])
        return lost, "frames lost", _outcome(r), (f"{r['connects']} connects at {r['connect_rate_hz']:.0f}/s; "
                                                  f"{r['captures']} watcher frames")

    def sigint(rig, work):
        r = H.interrupted(rig)
        return r["hold_reaction_sim_s"], "s to Hold", _outcome(r), (f"exit {r['rc']} after {r['exit_wall_s']:.2f} s "
                                                                   f"wall; picture {r['png']}")

    def sim_killed(rig, work):
        r = H.simulator_killed(harness.tinycity.make_tiny_city(work / "city"), work)
        return r["said_after_wall_s"], "s wall", _outcome(r), f"exit {r['rc']} after {r['exit_after_wall_s']:.2f} s"

    def forged(rig, work):
        r = H.forged_future_packet(rig, work / KEY_FILE)
        return (r["max_position_age_sim_s"], "s pos. gap", _outcome(r), f"{r['positions_after']} positions after")

    def wrong_camera(rig, work):
        r = H.wrong_camera_port(rig)
        return float(r["rc"]), "exit code", "refused" if r["rc"] == 2 else "?", (
            f"armed {r['armed_ever']}; log folder left {r['log_dir_exists']}")

    return {"forged": ({"relay": True, "speedup": 2.0, "signed": True}, forged),
            "flood_5000": ({"speedup": 5.0}, flood(5000)), "flood_50000": ({"speedup": 5.0}, flood(50000)),
            "churn": ({}, churn), "sigint": ({}, sigint),
            "sim_killed": (None, sim_killed), "wrong_camera": ({}, wrong_camera)}


def _outcome(r) -> str:
    s = r.get("summary") or {}
    return str(s.get("outcome", f"exit {r.get('rc')}"))


def _rig_starter(harness, root: Path, opts: dict | None):
    """work -> the attack's rig (None: the attack starts its own); `signed`: a fresh key in work/KEY_FILE."""
    def start(work: Path):
        if opts is None:
            return None
        kw = {k: v for k, v in opts.items() if k != "signed"}
        if opts.get("signed"):
            key = work / KEY_FILE
            key.write_text(secrets.token_hex(32) + "\n")
            kw["sim_args"] = ["--signing-key-file", str(key)]
        return harness.Rig(root, work, **kw)
    return start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--only", default=None, help="comma-separated attack names")
    args = ap.parse_args()

    reliability_modules()
    import harness
    import hostile as H

    attacks = _attacks(H, harness)
    names = args.only.split(",") if args.only else list(attacks)
    print(f"attacks on the agent ({args.repeat} runs each)")
    print(f"{'attack':<13} {'figure':<12} {'median':>7} {'min':>7} {'max':>7}  outcomes; note (last run)")
    with tempfile.TemporaryDirectory(prefix="bench-hostile-") as tmp:
        root = harness.tinycity.make_tiny_city(Path(tmp) / "city")
        for name in names:
            opts, run = attacks[name]
            results = repeat_on_rigs(Path(tmp), name, args.repeat, _rig_starter(harness, root, opts), run)
            values, outcomes, unit, note = [], [], "", ""
            for r in results:
                if isinstance(r, str):
                    v, out, note = math.nan, "FAILED", r
                else:
                    v, unit, out, note = r
                values.append(v)
                outcomes.append(out)
            print(f"{name:<13} {unit:<12} {median_min_max(values)}  {','.join(sorted(set(outcomes)))}; {note}",
                  flush=True)


if __name__ == "__main__":
    main()
