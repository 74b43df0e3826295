"""`hett-uav mission`: validate or fly scripted missions (YAML files in missions/) closed loop.

Exit status of `mission run`: 0 every mission passed; 5 (EXIT_FLIGHT_FAILED) at least one failed its
expectations (the table says why); 2 a mission file is invalid (nothing flew); 1 an internal error.

`--jobs N` flies up to N missions at once (default: one per CPU). Each mission's vehicle runs in
lockstep with its agent, so a flight is the same flight however busy the machine is; every mission keeps
its own folder of logs (WORK_DIR/NAME) and its own result, and the table lists them in file order.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from pathlib import Path

from hett_uav.errors import EXIT_FLIGHT_FAILED, EXIT_OK, EXIT_REFUSED


def _jobs(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--jobs wants a whole number of missions >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"--jobs wants a whole number of missions >= 1, got {n}")
    return n


def default_jobs() -> int:
    """One mission per CPU this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="mission_command", metavar="ACTION", required=True)
    run_p = sub.add_parser("run", help="fly missions closed loop (agent and vehicle in separate processes)")
    run_p.add_argument("target", metavar="FILE_OR_DIR", help="a mission YAML file or a folder of them")
    run_p.add_argument("--data", default=None, help="CityNav data root (default: the built-in synthetic city)")
    run_p.add_argument("--work-dir", default=None, help="where logs go (default: runs/missions-<UTC time>)")
    run_p.add_argument("--json", action="store_true", help="also print the results as JSON on the last line")
    run_p.add_argument("--jobs", "-j", type=_jobs, default=None, metavar="N",
                       help=f"missions flown at once (default: one per CPU, here {default_jobs()}; 1 = one after "
                            "another)")
    check_p = sub.add_parser("check", help="validate mission files, and their maps, episodes, start poses, "
                                           "instructions and landmarks against the data, without flying")
    check_p.add_argument("target", metavar="FILE_OR_DIR")
    check_p.add_argument("--data", default=None, help="CityNav data root (default: the built-in synthetic city)")


def run(args) -> int:
    from hett_uav.onboard.missions import collect_missions, format_table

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
    jobs = min(args.jobs or default_jobs(), len(missions))
    t0 = time.monotonic()
    results = fly_all(missions, args.data, work, jobs)
    wall = time.monotonic() - t0
    print(format_table(results))
    print(f"{sum(r.passed for r in results)}/{len(results)} passed in {wall:.1f} s "
          f"({60.0 * len(results) / wall:.1f} missions per minute, {jobs} at a time); logs in {work}")
    if args.json:
        print(json.dumps([r.__dict__ for r in results]))
    return EXIT_OK if all(r.passed for r in results) else EXIT_FLIGHT_FAILED


def fly_all(missions: list, data_root, work: Path, jobs: int) -> list:
    """Fly `missions`, up to `jobs` at once; their results in the missions' order. An error raised by one
    mission's runner (e.g. MAVProxy missing) is raised once the others have ended; Ctrl-C cancels the
    missions still flying (their agents killed) and is raised too."""
    from concurrent.futures import ThreadPoolExecutor

    from hett_uav.citynav import cache
    from hett_uav.onboard.missions import run_mission

    cache.ensure_data(data_root)  # once, before any mission: the built-in city is generated on first use
    cancel = threading.Event()
    lock = threading.Lock()

    def say(text: str) -> None:
        with lock:
            print(text, flush=True)

    def one(m):
        say(f"mission {m.name}: {m.instruction or 'episode ' + m.episode!r}")
        r = run_mission(m, data_root, work, cancel=cancel)
        head = "  " if jobs == 1 else f"  {m.name}: "
        say(f"{head}{'PASS' if r.passed else 'FAIL'} {r.outcome} in {r.wall_time_s:.1f} s"
            + "".join(f"\n    {reason}" for reason in r.reasons))
        return r

    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="mission")
    futures = []
    try:
        futures = [pool.submit(one, m) for m in missions]
        for f in futures:
            while True:
                try:
                    f.exception(timeout=0.2)  # a timed wait, so Ctrl-C reaches this thread
                    break
                except TimeoutError:
                    continue
    except BaseException:
        cancel.set()
        for f in futures:
            f.cancel()
        raise
    finally:
        pool.shutdown(wait=True)
    return [f.result() for f in futures]  # the first runner error, in mission order, is raised here
