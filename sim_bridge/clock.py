"""Sim time for the whole vehicle: real time, accelerated (speedup K) or as fast as the CPU allows.

The vehicle advances sim time in fixed steps (`dt_s`); the clock says when, in wall time, the next
step is due. Every rate, timeout and timestamp of the vehicle reads `now_s`, so a run at speedup K
behaves exactly like one at 1x, only K times faster. If the CPU falls behind, the clock does not try
to catch up by more than `max_lag_wall_s` (sim time simply slows down); `ratio()` reports what was
achieved.
"""

from __future__ import annotations

import math
import time

from hett_uav.errors import HettError


class ClockError(HettError):
    """A clock configured with an impossible speedup or step."""


class SimClock:
    """Stepped sim clock paced against the wall clock (`speedup=None` or `inf`: unpaced)."""

    def __init__(self, speedup: float | None = 1.0, dt_s: float = 0.02, max_lag_wall_s: float = 0.25):
        if speedup is not None and not (speedup > 0.0):
            raise ClockError(f"speedup must be > 0 (or None for as fast as possible), got {speedup!r}")
        if not (0.0 < dt_s <= 0.1):
            raise ClockError(f"step dt_s must be in (0, 0.1] s, got {dt_s!r}")
        self.speedup = None if speedup is None or math.isinf(speedup) else float(speedup)
        self.dt_s = float(dt_s)
        self.max_lag_wall_s = max_lag_wall_s
        self.steps = 0
        self._now_s = 0.0
        self._wall0 = time.monotonic()
        self._pace_wall0 = self._wall0
        self._pace_sim0 = 0.0
        self.unix_epoch_s = time.time()

    @property
    def now_s(self) -> float:
        """Sim seconds since boot."""
        return self._now_s

    @property
    def time_boot_ms(self) -> int:
        return int(self._now_s * 1000.0) & 0xFFFFFFFF

    @property
    def time_usec(self) -> int:
        return int(self._now_s * 1e6)

    @property
    def unix_usec(self) -> int:
        """Sim-time Unix clock: the wall time at boot plus sim seconds since boot."""
        return int((self.unix_epoch_s + self._now_s) * 1e6)

    def restart_pacing(self) -> None:
        """Pace from now on (call when a loop starts, so set-up time is not counted as lag)."""
        self._pace_wall0 = time.monotonic()
        self._pace_sim0 = self._now_s
        self._wall0 = self._pace_wall0
        self._sim_at_wall0 = self._now_s

    def tick(self) -> float:
        """Advance sim time by one step; returns the new sim time."""
        self.steps += 1
        self._now_s = self.steps * self.dt_s
        return self._now_s

    def wall_due(self) -> float:
        """Monotonic wall time when the next step is due (now, when unpaced)."""
        if self.speedup is None:
            return time.monotonic()
        due = self._pace_wall0 + (self._now_s + self.dt_s - self._pace_sim0) / self.speedup
        now = time.monotonic()
        if now - due > self.max_lag_wall_s:
            # behind: rebase so sim time slows down instead of bursting to catch up
            self._pace_wall0 = now - (self._now_s + self.dt_s - self._pace_sim0) / self.speedup
            due = now
        return due

    def ratio(self) -> float:
        """Achieved sim seconds per wall second since the loop started."""
        wall = time.monotonic() - self._wall0
        sim = self._now_s - getattr(self, "_sim_at_wall0", 0.0)
        return sim / wall if wall > 0 else 0.0
