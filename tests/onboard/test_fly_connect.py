"""A standalone `hett-uav sim` prints the `fly --connect` line that flies it; pasted as printed (plus a
policy that needs no checkpoint), it flies, with JSON only on stdout and live status on stderr."""

import json
import os
import shlex
import subprocess
import sys
import time

import pytest
from tinycity import MAP, make_tiny_city

from hett_uav.onboard.simproc import free_udp_port

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]


def _start_sim(root, api_port):
    cmd = [sys.executable, "-m", "hett_uav.cli", "sim", "--data", str(root), "--map", MAP, "--speedup", "10",
           "--api-port", str(api_port), "--gcs-port", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)
    lines, deadline = [], time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if line.startswith("sim ready"):
            return proc, lines
    proc.kill()
    raise AssertionError(f"the sim did not get ready: {lines}")


def test_the_printed_fly_line_flies_the_standalone_sim(tmp_path):
    root = make_tiny_city(tmp_path / "tiny")
    api_port = free_udp_port()
    proc, lines = _start_sim(root, api_port)
    try:
        paste = [line for line in lines if line.startswith("to fly it: ")]
        assert len(paste) == 1, lines
        argv = shlex.split(paste[0][len("to fly it: "):])
        assert argv[:4] == ["hett-uav", "fly", "--connect", f"udpin:127.0.0.1:{api_port}"]
        assert "--camera" in argv and argv[argv.index("--map") + 1] == MAP
        cmd = [sys.executable, "-m", "hett_uav.cli", *argv[1:], "--policy", "scripted", "--json",
               "--log-dir", str(tmp_path / "logs")]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=150, check=False)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    stdout = out.stdout.strip().splitlines()
    assert len(stdout) == 1, f"--json must leave only the JSON on stdout, got {stdout}"
    summary = json.loads(stdout[0])
    assert out.returncode == summary["exit_code"] == 0, out.stderr[-2000:]
    assert summary["outcome"] == "arrived" and summary["goal_distance_m"] < 10.0
    assert f"waiting for heartbeat on udpin:127.0.0.1:{api_port}" in out.stderr
    assert "summary: arrived (the policy stopped" in out.stderr
    status = [line for line in out.stderr.splitlines() if line.startswith("status: ")]
    assert status and all(" m AGL " in line and "battery" in line for line in status)
    assert any(" goal " in line and "OFFBOARD" in line for line in status)
