"""Sim time for the whole vehicle: real time, accelerated (speedup K) or as fast as the CPU allows.

The vehicle advances sim time in fixed steps (`dt_s`); the clock says when, in wall time, the next
step is due. Every rate, timeout and timestamp of the vehicle reads `now_s`, so a run at speedup K
behaves exactly like one at 1x, only K times faster. If the CPU falls behind, the clock does not try
to catch up by more than `max_lag_wall_s` (sim time simply slows down); `ratio()` reports what was
achieved.

Lockstep (`lockstep_timeout_wall_s` set): one client may hold the clock. `run_until(t)` lets sim time
run up to `t` and returns once the vehicle stands still there; the vehicle then waits (serving its
sockets, stepping nothing) until the next `run_until`. A client that neither asks again nor
`release`s within `lockstep_timeout_wall_s` of wall time loses its hold: the clock runs free again,
so a dead or hung client cannot freeze the vehicle (its offboard-loss failsafe then acts).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from hett_uav.errors import HettError


class ClockError(HettError):
    """A clock configured with an impossible speedup or step."""


class SimClock:
    """Stepped sim clock paced against the wall clock (`speedup=None` or `inf`: unpaced)."""

    def __init__(self, speedup: float | None = 1.0, dt_s: float = 0.02, max_lag_wall_s: float = 0.25,
                 lockstep_timeout_wall_s: float | None = None):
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
        if lockstep_timeout_wall_s is not None and not lockstep_timeout_wall_s > 0:
            raise ClockError(f"lockstep timeout must be > 0 s, got {lockstep_timeout_wall_s!r}")
        self.lockstep_timeout_wall_s = lockstep_timeout_wall_s
        self.hold_until_s: float | None = None
        self.on_grant: Callable[[], None] = lambda: None
        self.holds = 0
        self.releases_by_timeout = 0
        self._ls = threading.Condition()
        self._grants = 0
        self._announced = 0
        self._held_since_wall = math.inf
        self._hold_timeout_wall_s = lockstep_timeout_wall_s  # of the current hold (the boot hold's may be longer)

    @property
    def lockstep(self) -> bool:
        """Whether a client may hold this clock (`hett-uav sim --lockstep`)."""
        return self.lockstep_timeout_wall_s is not None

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

    # ------------------------------------------------------------------ lockstep
    def blocked(self) -> bool:
        """True while a lockstep hold forbids the next step."""
        until = self.hold_until_s
        return until is not None and self._now_s + self.dt_s > until + 1e-9

    def run_until(self, until_s: float, timeout_wall_s: float = 30.0) -> float | None:
        """Hold the clock at the last step <= `until_s`; wait until the vehicle stands there.

        Returns the sim time held at, or None if the vehicle did not get there in `timeout_wall_s`."""
        with self._ls:
            self._grants += 1
            gen = self._grants
            self.hold_until_s = float(until_s)
        self.on_grant()
        deadline = time.monotonic() + timeout_wall_s
        with self._ls:
            while self._announced < gen:
                left = deadline - time.monotonic()
                if left <= 0 or self.hold_until_s is None:
                    return None
                self._ls.wait(left)
            return self._now_s

    def hold_at_boot(self, timeout_wall_s: float | None = None) -> None:
        """Stand still at t=0 until the first `run_until`, or until `timeout_wall_s` (default: the lockstep
        timeout) from now: a client that starts the vehicle and then loads its own policy asks for longer."""
        if timeout_wall_s is not None and not timeout_wall_s > 0:
            raise ClockError(f"boot hold timeout must be > 0 s, got {timeout_wall_s!r}")
        with self._ls:
            self.hold_until_s = 0.0
            self._held_since_wall = time.monotonic()
            if timeout_wall_s is not None:
                self._hold_timeout_wall_s = float(timeout_wall_s)

    def release(self) -> None:
        """End the hold: the clock runs free (paced at `speedup`)."""
        with self._ls:
            self.hold_until_s = None
            self._ls.notify_all()
        self.on_grant()

    def hold_pending(self) -> bool:
        """A hold the vehicle has reached but not yet announced (it sends its marker, then `announce`s)."""
        return self.blocked() and self._announced < self._grants

    def announce(self) -> None:
        """Called by the vehicle loop once it stands still at the hold and has sent what was due."""
        with self._ls:
            self._announced = self._grants
            self.holds += 1
            self._held_since_wall = time.monotonic()
            self._hold_timeout_wall_s = self.lockstep_timeout_wall_s
            self._ls.notify_all()

    def hold_expired(self) -> bool:
        """A hold older than the lockstep timeout (the client is gone or hung): release it; True if so."""
        if self.hold_until_s is None or self.lockstep_timeout_wall_s is None:
            return False
        if time.monotonic() - self._held_since_wall <= self._hold_timeout_wall_s:
            return False
        self.releases_by_timeout += 1
        self.release()
        return True

    def hold_wait_wall_s(self) -> float:
        """Wall seconds the vehicle may wait in the current hold before `hold_expired`."""
        if self.lockstep_timeout_wall_s is None:
            return 0.05
        return max(0.0, self._held_since_wall + self._hold_timeout_wall_s - time.monotonic())

    @property
    def hold_timeout_wall_s(self) -> float | None:
        """Wall seconds the current hold lasts without a request (the boot hold's own, then the lockstep timeout)."""
        return self._hold_timeout_wall_s

    def resume_pacing(self) -> None:
        """Pace from now on after a hold, without resetting `ratio()`'s origin."""
        self._pace_wall0 = time.monotonic()
        self._pace_sim0 = self._now_s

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
