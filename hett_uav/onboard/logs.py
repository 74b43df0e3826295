"""Flight logs: a MAVLink .tlog of the link, a JSONL of decisions and events, a summary and a PNG.

The .tlog and the JSONL are append-only streams: each record goes out in one `os.write` on an unbuffered
descriptor, so a `kill -9` of the agent leaves both readable up to the last record (the page cache keeps
what was written; only power loss could drop it). They cannot be written atomically as whole files;
`summary.json` and `flight.png` are, after the flight.

The .tlog format is what mavutil writes: for every message an 8-byte big-endian time in microseconds,
then the raw MAVLink packet. The time is the vehicle's: UNIX time when the vehicle was first heard, plus
its boot clock (time_boot_ms) since, so at speedup 5 a 100 s flight spans 100 s of the log and
`mavflighttime.py` / `mavlogdump.py` show sim durations, not the 20 s of wall clock. Both directions are logged (what the agent received and sent),
so `mavlogdump.py flight.tlog` shows the vehicle's telemetry, the agent's setpoints and its STATUSTEXT.

The PNG is a post-flight report: it is drawn after the flight has ended, from the data root's orthophoto.
The agent never reads a world raster while flying.
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
from pathlib import Path
from typing import Any

from hett_uav.io import atomic_write, write_bytes


class AppendLog:
    """An append-only file where each record is one write(2) call on an O_APPEND descriptor."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._lock = threading.Lock()
        self.records = 0

    def write(self, data: bytes) -> None:
        with self._lock:
            if self._fd < 0:
                return
            os.write(self._fd, data)
            self.records += 1

    def close(self) -> None:
        with self._lock:
            if self._fd >= 0:
                os.fsync(self._fd)
                os.close(self._fd)
                self._fd = -1


class TlogWriter(AppendLog):
    """The link's messages in mavutil's .tlog format, stamped in vehicle time; `on_message(msg, outgoing)`
    is the link's hook. Between vehicle messages the clock runs at `speedup` sim seconds per wall second."""

    def __init__(self, path: str | Path, speedup: float = 1.0):
        super().__init__(path)
        self.speedup = float(speedup)
        self._epoch_s: float | None = None  # UNIX time of vehicle boot time 0
        self._boot_s = 0.0
        self._boot_at = 0.0
        self._last_us = 0

    def vehicle_stamp_s(self, msg=None, outgoing: bool = False) -> float:
        """The log time of a message now: the vehicle's boot clock from UNIX time at first contact."""
        now = time.monotonic()
        tb = None if outgoing or msg is None else getattr(msg, "time_boot_ms", None)
        if isinstance(tb, int) and msg.get_srcComponent() == 1:
            if self._epoch_s is None:
                self._epoch_s = time.time() - tb / 1000.0
            self._boot_s, self._boot_at = tb / 1000.0, now
            return self._epoch_s + self._boot_s
        if self._epoch_s is None:
            return time.time()
        return self._epoch_s + self._boot_s + (now - self._boot_at) * self.speedup

    def on_message(self, msg, outgoing: bool = False) -> None:
        buf = msg.get_msgbuf()
        if not buf:
            return
        with self._lock:
            us = max(self._last_us, int(self.vehicle_stamp_s(msg, outgoing) * 1e6))
            self._last_us = us
        self.write(struct.pack(">Q", us) + bytes(buf))


def _jsonable(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


class DecisionLog(AppendLog):
    """One JSON object per line: `{"kind": "decision"|"event", ...}`."""

    def record(self, kind: str, **fields: Any) -> None:
        rec = {"kind": kind, "wall_time_s": round(time.time(), 3), **fields}
        self.write((json.dumps(_jsonable(rec), separators=(",", ":")) + "\n").encode("utf-8"))


def read_jsonl(path: str | Path) -> list[dict]:
    """Read a decisions log, ignoring a torn last line (the agent may have been killed mid-write)."""
    out = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


class FlightLogs:
    """The log folder of one flight: flight.tlog, decisions.jsonl, summary.json, flight.png."""

    def __init__(self, log_dir: str | Path, speedup: float = 1.0):
        self.dir = Path(log_dir)
        self.created = not self.dir.exists()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.tlog = TlogWriter(self.dir / "flight.tlog", speedup)
        self.decisions = DecisionLog(self.dir / "decisions.jsonl")

    def discard(self, also: tuple[str, ...] = ()) -> bool:
        """Remove the logs of a flight that never started (nothing armed): the files this object wrote
        and the named `also` files, then the folder if it made it and nothing else is left.
        True if the folder is gone."""
        self.close()
        for p in (self.tlog.path, self.decisions.path, *(self.dir / name for name in also)):
            p.unlink(missing_ok=True)
        if self.created:
            try:
                self.dir.rmdir()
                return True
            except OSError:
                return False
        return False

    @property
    def tlog_path(self) -> Path:
        return self.tlog.path

    @property
    def decisions_path(self) -> Path:
        return self.decisions.path

    @property
    def summary_path(self) -> Path:
        return self.dir / "summary.json"

    @property
    def png_path(self) -> Path:
        return self.dir / "flight.png"

    def write_summary(self, summary: dict) -> None:
        with atomic_write(self.summary_path) as f:
            json.dump(_jsonable(summary), f, indent=2)

    def close(self) -> None:
        self.tlog.close()
        self.decisions.close()


def draw_flight_png(path: str | Path, rgb_png: str | Path, bounds, track_xy: list[tuple[float, float]],
                    decisions: list[dict], start_xy: tuple[float, float] | None = None,
                    target_xy: tuple[float, float] | None = None, max_px: int = 1200,
                    title: str = "") -> None:
    """Post-flight: the track (white), predicted goals (coarse orange, fine cyan), the stage switch (magenta
    ring), start (green), the known target (red ring, 20 m success radius) on the orthophoto."""
    import cv2
    import numpy as np

    img = cv2.imread(str(rgb_png), cv2.IMREAD_COLOR)
    if img is None:
        raise OSError(f"cannot read orthophoto {rgb_png}")
    h0, w0 = img.shape[:2]
    scale = min(1.0, max_px / max(h0, w0))
    if scale < 1.0:
        img = cv2.resize(img, (int(round(w0 * scale)), int(round(h0 * scale))), interpolation=cv2.INTER_AREA)
    img = (img.astype(np.float32) * 0.8).astype(np.uint8)
    px_per_m = img.shape[1] / (bounds.x_max - bounds.x_min)

    def px(x, y, *_):
        return (int(round((x - bounds.x_min) * px_per_m)), int(round((bounds.y_max - y) * px_per_m)))

    if len(track_xy) >= 2:
        cv2.polylines(img, [np.array([px(*p) for p in track_xy], np.int32)], False, (255, 255, 255), 2, cv2.LINE_AA)
    prev_stage = None
    for d in decisions:
        goal = d.get("goal_xy_map")
        stage = d.get("stage")
        if goal and None not in goal:
            colour = (0, 165, 255) if stage == "coarse" else (255, 255, 0) if stage == "fine" else (200, 200, 200)
            cv2.drawMarker(img, px(*goal), colour, cv2.MARKER_CROSS, 14, 2)
        tgt = d.get("target_xy_map")
        if tgt and None not in tgt:
            cv2.circle(img, px(*tgt), 3, (0, 255, 255), -1)
        if prev_stage == "coarse" and stage in ("fine", "stop") and d.get("pose_xy_map"):
            cv2.circle(img, px(*d["pose_xy_map"]), 12, (255, 0, 255), 2, cv2.LINE_AA)
        prev_stage = stage
    if start_xy is not None:
        cv2.circle(img, px(*start_xy), 7, (0, 200, 0), -1)
    if target_xy is not None:
        cv2.circle(img, px(*target_xy), max(3, int(20 * px_per_m)), (0, 0, 255), 2, cv2.LINE_AA)
    if track_xy:
        cv2.circle(img, px(*track_xy[-1]), 6, (255, 255, 255), -1)
    if title:
        cv2.putText(img, title[:90], (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    legend = [("track", (255, 255, 255)), ("coarse goal", (0, 165, 255)), ("fine goal", (255, 255, 0)),
              ("setpoint step", (0, 255, 255)), ("stage switch", (255, 0, 255)), ("start", (0, 200, 0))]
    if target_xy is not None:
        legend.append(("target, 20 m", (0, 0, 255)))
    y0 = img.shape[0] - 10 - 18 * len(legend)
    cv2.rectangle(img, (4, y0 - 14), (150, img.shape[0] - 4), (0, 0, 0), -1)
    for i, (label, colour) in enumerate(legend):
        y = y0 + 18 * i
        cv2.circle(img, (14, y - 4), 5, colour, -1)
        cv2.putText(img, label, (26, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError("PNG encoding failed")
    write_bytes(path, buf.tobytes())
