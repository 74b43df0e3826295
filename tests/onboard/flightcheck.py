"""Checks shared by the consecutive-flight tests: how far each step ended from its setpoint, and the
local origin each flight flew in (both read from a flight's decisions.jsonl)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from itertools import pairwise
from pathlib import Path

from hett_uav.onboard.logs import read_jsonl


def step_errors_m(decisions: list[dict]) -> list[float]:
    """Horizontal distance between each step's target and the pose the next decision was taken at."""
    out = []
    for before, after in pairwise(decisions):
        if before["stop"]:
            break
        tx, ty = before["target_xy_map"][:2]
        px, py = after["pose_xy_map"][:2]
        out.append(math.hypot(tx - px, ty - py))
    return out


def read_flight(log_dir: Path) -> tuple[list[dict], dict]:
    """(the decisions, the 'local origin' event) of one flight's logs."""
    recs = read_jsonl(Path(log_dir) / "decisions.jsonl")
    decisions = [r for r in recs if r["kind"] == "decision"]
    origin = next(r for r in recs if r["kind"] == "event" and r.get("text") == "local origin")
    return decisions, origin


def fly_cli(args: list[str], timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    """`hett-uav fly ARGS` as its own process (a fresh agent each flight, as a user would run it)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "hett_uav.cli", "fly", *args], capture_output=True, text=True,
                          timeout=timeout_s, env=env, check=False)
