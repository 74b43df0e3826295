"""What several bench scripts share: CPU hogs beside a run, and repeated runs on fresh reliability rigs.

A bench script imports it as `import _common` (Python puts the script's folder, bench/, on sys.path).
"""

from __future__ import annotations

import contextlib
import math
import os
import statistics
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


@contextlib.contextmanager
def cpu_hogs(on: bool) -> Iterator[list[subprocess.Popen]]:
    """With `on`, one busy-looping process per CPU (a loaded CI runner) for the length of the block."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 1)] \
        if on else []
    try:
        yield hogs
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def reliability_modules() -> None:
    """Put tests/reliability on sys.path: its harness (`Rig`) and scenarios are what these benches run."""
    path = str(REPO / "tests" / "reliability")
    if path not in sys.path:
        sys.path.insert(0, path)


def repeat_on_rigs(tmp: Path, name: str, repeat: int, start_rig: Callable[[Path], object | None],
                   run: Callable[[object | None, Path], tuple]) -> list[tuple | str]:
    """`run(rig, work)` `repeat` times, each in a fresh folder TMP/NAME-I on a fresh rig (`start_rig(work)`;
    None: the run starts what it needs), the rig closed after each run. Each result is `run`'s tuple (its
    figure first), or for a run whose check failed (AssertionError) the first line of the message."""
    results: list[tuple | str] = []
    for i in range(repeat):
        work = Path(tmp) / f"{name}-{i}"
        work.mkdir()
        rig = None
        try:
            rig = start_rig(work)
            results.append(run(rig, work))
        except AssertionError as exc:
            results.append((str(exc).splitlines() or [type(exc).__name__])[0][:80])
        finally:
            if rig is not None:
                rig.close()
    return results


def median_min_max(values: list[float]) -> str:
    """The median, min and max of the finite values, 7 columns each ("-" each when there are none)."""
    ok = [v for v in values if math.isfinite(v)]
    if not ok:
        return " ".join(["      -"] * 3)
    return " ".join(f"{v:7.2f}" for v in (statistics.median(ok), min(ok), max(ok)))
