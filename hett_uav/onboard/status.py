"""A live status line once a (wall) second while the vehicle is armed: where it is, how high, its mode,
battery and how far the policy's goal is. It goes to stderr, so `fly --json | jq` still works."""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Self, TextIO


def status_line(agent, t) -> str:
    """One line of the vehicle's state as the agent sees it (position in xy_map, altitude AGL)."""
    if not t.has_position:
        return f"status: no position yet; mode {t.mode}"
    x, y, z, _ = agent.pose_of(t)
    parts = [f"status: t {t.vehicle_time_s:7.1f} s", f"x {x:8.1f} y {y:8.1f}",
             f"alt {z - agent.ground_level_m:5.1f} m AGL", f"{t.mode}{' armed' if t.armed else ''}"]
    parts.append(f"battery {t.battery_pct:.0f}%" if math.isfinite(t.battery_pct) else "battery n/a")
    goal = agent.goal_xy_map
    parts.append(f"goal {math.hypot(goal[0] - x, goal[1] - y):6.1f} m" if goal else "goal not decided yet")
    if t.position_age_s > 1.0:
        parts.append(f"STALE {t.position_age_s:.1f} s")
    return "  ".join(parts)


class StatusPrinter:
    """Prints `status_line` every `period_wall_s` while the vehicle is armed, from a daemon thread."""

    def __init__(self, agent, period_wall_s: float = 1.0, out: TextIO | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.agent, self.period_wall_s = agent, period_wall_s
        self.out = out if out is not None else sys.stderr
        self.lines = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fly-status", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period_wall_s):
            try:
                t = self.agent.vehicle.telemetry()
                if not t.armed:
                    continue
                print(status_line(self.agent, t), file=self.out, flush=True)
                self.lines += 1
            except (OSError, ValueError, AttributeError):
                continue  # a status line is never worth ending a flight for

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
