"""`hett-uav mission`: validate or fly scripted missions (YAML files in missions/) closed loop.

Exit status of `mission run`: 0 every mission passed; 5 (EXIT_FLIGHT_FAILED) at least one failed its
expectations (the table says why); 2 a mission file is invalid (nothing flew); 1 an internal error.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from hett_uav.errors import EXIT_FLIGHT_FAILED, EXIT_OK, EXIT_REFUSED


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="mission_command", metavar="ACTION", required=True)
    run_p = sub.add_parser("run", help="fly missions closed loop (agent and vehicle in separate processes)")
    run_p.add_argument("target", metavar="FILE_OR_DIR", help="a mission YAML file or a folder of them")
    run_p.add_argument("--data", default=None, help="CityNav data root (default: the built-in synthetic city)")
    run_p.add_argument("--work-dir", default=None, help="where logs go (default: runs/missions-<UTC time>)")
    run_p.add_argument("--json", action="store_true", help="also print the results as JSON on the last line")
    check_p = sub.add_parser("check", help="validate mission files, and their maps, episodes, start poses, "
                                           "instructions and landmarks against the data, without flying")
    check_p.add_argument("target", metavar="FILE_OR_DIR")
    check_p.add_argument("--data", default=None, help="CityNav data root (default: the built-in synthetic city)")


def run(args) -> int:
    from hett_uav.onboard.missions import collect_missions, format_table, run_mission

    missions = collect_missions(args.target)
    if args.mission_command == "check":
        from hett_uav.onboard.missions import check_mission

        bad = 0
        for m in missions:
            problems = check_mission(m, args.data)
            bad += bool(problems)
            print(f"{m.path}: " + ("ok" if not problems else "NOT OK") + f" ({m.name})")
            for p in problems:
                print(f"  {p}")
        if bad:
            print(f"{bad} of {len(missions)} missions would not fly as written")
        return EXIT_REFUSED if bad else EXIT_OK
    work = Path(args.work_dir or Path("runs") / time.strftime("missions-%Y%m%d-%H%M%S", time.gmtime()))
    results = []
    t0 = time.monotonic()
    for m in missions:
        print(f"mission {m.name}: {m.instruction or 'episode ' + m.episode!r}", flush=True)
        r = run_mission(m, args.data, work)
        print(f"  {'PASS' if r.passed else 'FAIL'} {r.outcome} in {r.wall_time_s:.1f} s", flush=True)
        for reason in r.reasons:
            print(f"    {reason}", flush=True)
        results.append(r)
    wall = time.monotonic() - t0
    print(format_table(results))
    print(f"{sum(r.passed for r in results)}/{len(results)} passed in {wall:.1f} s "
          f"({60.0 * len(results) / wall:.1f} missions per minute); logs in {work}")
    if args.json:
        print(json.dumps([r.__dict__ for r in results]))
    return EXIT_OK if all(r.passed for r in results) else EXIT_FLIGHT_FAILED
