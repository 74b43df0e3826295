"""What the vehicle refused to act on: counters by reason, and rate-limited STATUSTEXT reports.

Every received frame is either accepted or dropped for one reason (corrupt, unknown message id,
unsigned, bad signature, replay, invalid value, ...). The counters are the in-process API
(`SimVehicle.rx.counts`), feed SYS_STATUS `errors_comm` / `drop_rate_comm`, and are summarised in a
STATUSTEXT at most once per `REPORT_SIM_S` of sim time and `REPORT_WALL_S` of wall time, so a flood
of garbage cannot turn into a flood of STATUSTEXT.
"""

from __future__ import annotations

import time
from collections import deque

REPORT_SIM_S = 5.0
REPORT_WALL_S = 1.0
DROP_RATE_WINDOW_S = 5.0

#: Reasons a received frame is dropped (the keys of `RxStats.counts`, besides "accepted").
REASONS = ("corrupt", "truncated", "unknown id", "unsigned", "bad signature", "replay", "invalid value",
           "own id", "peer refused")


class RxStats:
    """Counts of received frames by outcome; `report(now_s)` gives a summary text when one is due."""

    def __init__(self):
        self.counts: dict[str, int] = {"accepted": 0, **{r: 0 for r in REASONS}}
        self.last_problem: dict[str, str] = {}
        self._reported = dict(self.counts)
        self._last_report_sim = -REPORT_SIM_S
        self._last_report_wall = -REPORT_WALL_S
        self._window: deque[tuple[float, int, int]] = deque()

    def accept(self) -> None:
        self.counts["accepted"] += 1

    def drop(self, reason: str, detail: str = "", n: int = 1) -> None:
        self.counts[reason] += n
        if detail:
            self.last_problem[reason] = detail[:120]

    @property
    def dropped(self) -> int:
        return sum(v for k, v in self.counts.items() if k != "accepted")

    @property
    def total(self) -> int:
        return self.dropped + self.counts["accepted"]

    def drop_rate_cpct(self, now_s: float) -> int:
        """Share of frames dropped over the last few sim seconds, in centi-percent (SYS_STATUS units)."""
        self._window.append((now_s, self.total, self.dropped))
        while len(self._window) > 2 and self._window[0][0] < now_s - DROP_RATE_WINDOW_S:
            self._window.popleft()
        t0, total0, dropped0 = self._window[0]
        n = self.total - total0
        return int(round(10000 * (self.dropped - dropped0) / n)) if n > 0 else 0

    def report(self, now_s: float) -> str | None:
        """'Input dropped: 12 unsigned, 3 corrupt' for the drops since the last report, if one is due."""
        wall = time.monotonic()
        if now_s - self._last_report_sim < REPORT_SIM_S or wall - self._last_report_wall < REPORT_WALL_S:
            return None
        new = {r: self.counts[r] - self._reported[r] for r in REASONS if self.counts[r] > self._reported[r]}
        if not new:
            return None
        self._reported = dict(self.counts)
        self._last_report_sim, self._last_report_wall = now_s, wall
        parts = [f"{n} {r}" for r, n in sorted(new.items(), key=lambda kv: -kv[1])]
        text = "Input dropped: " + ", ".join(parts)
        worst = max(new, key=new.get)
        if worst in self.last_problem:
            text += f" ({self.last_problem[worst]})"
        return text
