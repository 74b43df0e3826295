"""Lockstep: one episode flown by HETT at two speedups is the same flight, decision for decision.

`hett-uav fly` holds its simulator's clock while it decides, so neither the speedup nor the load of the
machine changes what the vehicle did by the time a frame is taken (bench/bench_lockstep.py measures
speedups 5, 20, 50 and max, also beside a CPU hog).
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hett_uav.onboard.logs import read_jsonl

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]


@pytest.fixture(scope="module")
def builtin_root():
    from hett_uav.citynav import cache

    return cache.ensure_data(None, progress=False)


def _fly(root, speedup: str, log_dir: Path, lockstep: bool = True) -> tuple[dict, list[dict]]:
    cmd = [sys.executable, "-m", "hett_uav.cli", "fly", "--data", str(root), "--episode", "val_seen:2",
           "--speedup", speedup, "--gcs-port", "0", "--json", "--no-png", "--log-dir", str(log_dir),
           "--lockstep" if lockstep else "--no-lockstep"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert out.returncode in (0, 3), out.stdout[-2000:] + out.stderr[-2000:]  # arrived or step limit
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["exit_code"] == out.returncode
    decisions = [r for r in read_jsonl(log_dir / "decisions.jsonl") if r["kind"] == "decision"]
    return summary, decisions


def test_an_episode_is_the_same_flight_at_speedup_20_and_max(builtin_root, tmp_path):
    from hett_uav.policy import checkpoint

    path = checkpoint.default_checkpoint_path()
    if path is None or not Path(path).exists():
        pytest.skip("no shipped HETT checkpoint installed")
    slow, slow_d = _fly(builtin_root, "20", tmp_path / "x20")
    fast, fast_d = _fly(builtin_root, "max", tmp_path / "max")
    assert slow["lockstep"] and fast["lockstep"] and fast["speedup"] == "max"
    assert slow["outcome"] == fast["outcome"] and slow["exit_code"] == fast["exit_code"]
    assert slow["steps"] == fast["steps"] == len(fast_d) >= 4  # several decisions (the shipped checkpoint: 5)
    for a, b in zip(slow_d, fast_d, strict=True):  # every decision was taken at the same pose, to the same target
        assert a["pose_xy_map"] == pytest.approx(b["pose_xy_map"], abs=1e-6)
        assert a["target_xy_map"] == pytest.approx(b["target_xy_map"], abs=1e-6)
        assert a["frame_capture_time_s"] - slow_d[0]["frame_capture_time_s"] == pytest.approx(
            b["frame_capture_time_s"] - fast_d[0]["frame_capture_time_s"], abs=1e-6)
    assert slow["final_xy_map"] == pytest.approx(fast["final_xy_map"], abs=1e-6)
    assert slow["sim_time_s"] == pytest.approx(fast["sim_time_s"], abs=0.05)
