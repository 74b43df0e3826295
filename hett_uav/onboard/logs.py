"""Flight logs: a MAVLink .tlog of the link, a JSONL of decisions and events, a summary and a PNG.

The .tlog and the JSONL are append-only streams: each record goes out in one `os.write` on an unbuffered
descriptor, so a `kill -9` of the agent leaves both readable up to the last record (the page cache keeps
what was written; only power loss could drop it). They cannot be written atomically as whole files;
`summary.json` and `flight.png` are, after the flight.

The .tlog format is what mavutil writes: for every message an 8-byte big-endian time in microseconds,
then the raw MAVLink packet. The time is the vehicle's: UNIX time when the vehicle was first heard, plus
its boot clock (time_boot_ms) since, so at speedup 5 a 100 s flight spans 100 s of the log and
`mavflighttime.py` / `mavlogdump.py` show sim durations, not the 20 s of wall clock. Both directions are
logged (what the agent received and sent), so `mavlogdump.py flight.tlog` shows the vehicle's telemetry,
the agent's setpoints and its STATUSTEXT.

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
    is the link's hook. Between vehicle messages the clock runs at `speedup` sim seconds per wall second
    (inf: it stands still, for an unpaced or lockstepped vehicle whose clock only its messages tell)."""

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
        if math.isinf(self.speedup):  # unpaced or lockstep: the vehicle's clock is only what it says
            return self._epoch_s + self._boot_s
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


#: the flight picture's marks (BGR) and what the legend calls them
FLIGHT_MARKS = {
    "track": (255, 255, 255), "start": (0, 200, 0), "end": (255, 255, 255), "grounded landmark": (255, 160, 60),
    "coarse goal (policy)": (0, 165, 255), "fine goal (policy)": (255, 255, 0), "setpoint step": (0, 255, 255),
    "coarse -> fine switch": (255, 0, 255), "target, 20 m radius": (0, 0, 255),
}


def nice_scale_m(span_m: float) -> float:
    """A round scale-bar length near a fifth of `span_m` (1, 2 or 5 times a power of ten)."""
    want = max(span_m / 5.0, 1e-3)
    base = 10.0 ** math.floor(math.log10(want))
    return max(m * base for m in (1.0, 2.0, 5.0) if m * base <= want) if want >= base else base


def report_background(rgb_png: str | Path, max_px: int = 1200, cache: Path | None = None):
    """The orthophoto as the flight picture shows it: BGR, at most `max_px` on its longer side, dimmed
    to 80 %. `cache`: a folder that keeps it for the next flight on this map (the map's decoded folder,
    hett_uav.citynav.decoded.cache_folder; used only if it exists)."""
    import cv2
    import numpy as np

    kept = None if cache is None else Path(cache) / f"report{int(max_px)}.npy"
    if kept is not None and kept.is_file():
        try:
            return np.load(kept)
        except (OSError, ValueError):
            pass
    img = cv2.imread(str(rgb_png), cv2.IMREAD_COLOR)
    if img is None:
        raise OSError(f"cannot read orthophoto {rgb_png}")
    h0, w0 = img.shape[:2]
    scale = min(1.0, max_px / max(h0, w0))
    if scale < 1.0:
        img = cv2.resize(img, (int(round(w0 * scale)), int(round(h0 * scale))), interpolation=cv2.INTER_AREA)
    img = (img.astype(np.float32) * 0.8).astype(np.uint8)
    if kept is not None and kept.parent.is_dir():
        import io

        buf = io.BytesIO()
        np.save(buf, img)
        try:
            write_bytes(kept, buf.getvalue())
        except OSError:
            pass
    return img


def draw_flight_png(path: str | Path, rgb_png: str | Path, bounds, track_xy: list[tuple[float, float]],
                    decisions: list[dict], start_xy: tuple[float, float] | None = None,
                    target_xy: tuple[float, float] | None = None, max_px: int = 1200,
                    title: str = "", landmarks: list[tuple[str, list]] | None = None,
                    caption: list[str] | None = None, cache: Path | None = None) -> None:
    """Post-flight: the flight on the orthophoto, with a scale bar and a north arrow on the map and,
    beside it, the title, `caption` lines (the summary) and the legend, so nothing covers the map.
    Marks: track, start, end, the grounded landmarks' outlines (`landmarks`: name, contour xy_map),
    predicted goals (coarse, fine), setpoint steps, the coarse -> fine switch, the known target.
    `cache`: see `report_background`."""
    import textwrap

    import cv2
    import numpy as np

    img = np.array(report_background(rgb_png, max_px, cache))
    px_per_m = img.shape[1] / (bounds.x_max - bounds.x_min)
    font, aa = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA
    c = FLIGHT_MARKS

    def px(x, y, *_):
        return (int(round((x - bounds.x_min) * px_per_m)), int(round((bounds.y_max - y) * px_per_m)))

    def label(at, text, colour, size=0.5):
        """White text on a box of `colour`, kept inside the image."""
        (tw, th), _ = cv2.getTextSize(text, font, size, 1)
        x = min(max(2, at[0]), img.shape[1] - tw - 6)
        y = min(max(th + 6, at[1]), img.shape[0] - 6)
        cv2.rectangle(img, (x - 3, y - th - 4), (x + tw + 3, y + 4), colour, -1)
        cv2.putText(img, text, (x, y), font, size, (0, 0, 0), 1, aa)

    for name, contour in landmarks or []:
        pts = np.array([px(*p[:2]) for p in contour], np.int32)
        if len(pts) >= 2:
            cv2.polylines(img, [pts], True, c["grounded landmark"], 3, aa)
            label((int(pts[:, 0].min()), int(pts[:, 1].min()) - 6), name, c["grounded landmark"])
    if len(track_xy) >= 2:
        cv2.polylines(img, [np.array([px(*p) for p in track_xy], np.int32)], False, c["track"], 2, aa)
    prev_stage = None
    for d in decisions:
        goal = d.get("goal_xy_map")
        stage = d.get("stage")
        if goal and None not in goal:
            colour = c["coarse goal (policy)"] if stage == "coarse" else c["fine goal (policy)"]
            cv2.drawMarker(img, px(*goal), colour, cv2.MARKER_CROSS, 14, 2)
        tgt = d.get("target_xy_map")
        if tgt and None not in tgt:
            cv2.circle(img, px(*tgt), 3, c["setpoint step"], -1)
        if prev_stage == "coarse" and stage in ("fine", "stop") and d.get("pose_xy_map"):
            cv2.circle(img, px(*d["pose_xy_map"]), 12, c["coarse -> fine switch"], 2, aa)
        prev_stage = stage
    if start_xy is not None:
        cv2.circle(img, px(*start_xy), 7, c["start"], -1)
    if target_xy is not None:
        cv2.circle(img, px(*target_xy), max(3, int(20 * px_per_m)), c["target, 20 m radius"], 2, aa)
    if track_xy:
        cv2.circle(img, px(*track_xy[-1]), 6, c["end"], -1)
        cv2.circle(img, px(*track_xy[-1]), 6, (0, 0, 0), 1, aa)
    # scale bar (bottom left) and north arrow (top right): +y of xy_map is north
    bar_m = nice_scale_m(bounds.x_max - bounds.x_min)
    bar_px = int(round(bar_m * px_per_m))
    x0, y0 = 14, img.shape[0] - 18
    cv2.rectangle(img, (x0 - 6, y0 - 26), (x0 + bar_px + 8, y0 + 10), (0, 0, 0), -1)
    cv2.line(img, (x0, y0), (x0 + bar_px, y0), (255, 255, 255), 3)
    for xt in (x0, x0 + bar_px):
        cv2.line(img, (xt, y0 - 6), (xt, y0 + 4), (255, 255, 255), 2)
    cv2.putText(img, f"{bar_m:g} m", (x0 + 2, y0 - 10), font, 0.5, (255, 255, 255), 1, aa)
    nx, ny = img.shape[1] - 30, 8
    cv2.rectangle(img, (nx - 18, ny), (nx + 18, ny + 70), (0, 0, 0), -1)
    cv2.putText(img, "N", (nx - 8, ny + 22), font, 0.7, (255, 255, 255), 2, aa)
    cv2.arrowedLine(img, (nx, ny + 64), (nx, ny + 30), (255, 255, 255), 3, aa, tipLength=0.4)
    # the panel beside the map: title, caption, legend
    panel_w = 340
    panel = np.full((img.shape[0], panel_w, 3), 30, np.uint8)
    y = 24
    for line in textwrap.wrap(title, 34)[:6]:
        cv2.putText(panel, line, (12, y), font, 0.55, (255, 255, 255), 1, aa)
        y += 22
    y += 6
    for text in caption or []:
        for line in textwrap.wrap(text, 40)[:4]:
            cv2.putText(panel, line, (12, y), font, 0.47, (210, 210, 210), 1, aa)
            y += 19
    y += 14
    cv2.putText(panel, "legend", (12, y), font, 0.5, (255, 255, 255), 1, aa)
    y += 22
    shown = [k for k in c if (k != "target, 20 m radius" or target_xy is not None)
             and (k != "grounded landmark" or landmarks)]
    for key in shown:
        colour = c[key]
        if key == "grounded landmark":
            cv2.rectangle(panel, (14, y - 11), (28, y + 1), colour, 2)
        elif key in ("coarse goal (policy)", "fine goal (policy)"):
            cv2.drawMarker(panel, (21, y - 5), colour, cv2.MARKER_CROSS, 12, 2)
        elif key in ("coarse -> fine switch", "target, 20 m radius"):
            cv2.circle(panel, (21, y - 5), 6, colour, 2, aa)
        elif key == "track":
            cv2.line(panel, (13, y - 5), (29, y - 5), colour, 2)
        else:
            cv2.circle(panel, (21, y - 5), 5, colour, -1)
        cv2.putText(panel, key, (38, y), font, 0.47, (255, 255, 255), 1, aa)
        y += 21
    out = np.concatenate([img, panel], axis=1)
    ok, buf = cv2.imencode(".png", out)
    if not ok:
        raise OSError("PNG encoding failed")
    write_bytes(path, buf.tobytes())
