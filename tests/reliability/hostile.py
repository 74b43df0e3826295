"""Hostile peers on the agent's link, one function each (issue 12): set the attack up on a Rig, make it, and
measure what happened. The tests assert on the dicts returned; `bench/bench_reliability_agent.py` prints
them. Every attack is made from 127.0.0.1 with OS-chosen ports, as a hostile process on the same machine
would make it; nothing needs privileges.
"""

from __future__ import annotations

import bisect
import itertools
import json
import math
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from harness import FAR_INSTRUCTION, MAP, PX4_HOLD, PX4_OFFBOARD, Rig, mode_name, read_tlog, wait_until

#: A HEARTBEAT claiming system 1, component 1, link 0 and the largest signing timestamp (2^48 - 1),
#: signed with a key nobody has: the packet that locked a signed agent out of its telemetry.
FORGED_FUTURE_HEARTBEAT = bytes.fromhex("fd09010000010100000000000000020c000003302600ffffffffffffef1d5964b1c8")


def _received(msgs: list, kind: str, since_s: float) -> list[float]:
    return [m._timestamp for m in msgs if m.get_type() == kind and m.get_srcComponent() == 1
            and m._timestamp >= since_s]


def _sent_setpoints(msgs: list) -> list[float]:
    return [m._timestamp for m in msgs if m.get_srcComponent() == 191
            and m.get_type().startswith("SET_POSITION_TARGET")]


def tlog_epoch_s(msgs: list) -> float:
    """The agent's .tlog is stamped in vehicle time (UNIX time of the vehicle's boot + its boot clock): the
    epoch, from the vehicle's own GLOBAL_POSITION_INT records, so a sim time from the ground station maps
    onto the log's time base."""
    offsets = sorted(m._timestamp - m.time_boot_ms / 1000.0 for m in msgs
                     if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcComponent() == 1)
    return offsets[len(offsets) // 2]


def max_gap_s(times: list[float], start: float, end: float) -> float:
    """The longest stretch of `start..end` without one of `times` (same units as the times)."""
    pts = [start] + sorted(t for t in times if start <= t <= end) + [end]
    return max(b - a for a, b in itertools.pairwise(pts))


def min_rate_hz(times: list[float], start: float, end: float, window_s: float = 1.0) -> float:
    """The fewest of `times` in any `window_s` window inside start..end, per second."""
    pts = sorted(t for t in times if start <= t <= end)
    if end - start < window_s:
        return len(pts) / (end - start) if end > start else math.nan
    counts = [bisect.bisect_left(pts, t + window_s) - bisect.bisect_left(pts, t)
              for t in [start, *pts] if t + window_s <= end]
    counts.append(len(pts) - bisect.bisect_left(pts, end - window_s))
    return min(counts) / window_s


def forged_future_packet(rig: Rig, key_file) -> dict:
    """The signed agent mid-flight gets the forged far-future HEARTBEAT twice: from the vehicle's own address
    (as a spoofed source would arrive; here sent through the relay that is the agent's peer) and from a
    stranger. Its telemetry must keep flowing and the flight complete."""
    agent = rig.start_agent(FAR_INSTRUCTION, extra=["--signing-key-file", str(key_file)])
    agent.wait_decisions(1)
    sim0 = rig.gcs.sim_now()
    rig.udp_relay.aside.sendto(FORGED_FUTURE_HEARTBEAT, ("127.0.0.1", rig.agent_port))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        stranger.sendto(FORGED_FUTURE_HEARTBEAT, ("127.0.0.1", rig.agent_port))
    rc = agent.wait(90.0)
    msgs = read_tlog(agent.log_dir / "flight.tlog")
    t0 = tlog_epoch_s(msgs) + sim0
    positions = _received(msgs, "GLOBAL_POSITION_INT", t0)
    setpoints = _sent_setpoints(msgs)
    end = max(setpoints) if setpoints else t0
    return {"attack": "forged far-future HEARTBEAT (wrong key, timestamp 2^48-1)", "rc": rc,
            "summary": agent.summary() if rc in (0, 3, 5) else None, "output": agent.output,
            "positions_after": len(positions), "max_position_age_sim_s": max_gap_s(positions, t0, end)}


def _raise_fd_limit(want: int) -> int:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = want if hard == resource.RLIM_INFINITY else min(want, hard)
    if soft != resource.RLIM_INFINITY and soft < target:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        soft = target
    return soft


def flood(port: int, n: int, batch: int = 5000) -> dict:
    """`n` one-byte datagrams to 127.0.0.1:`port`, sent from `batch` sockets open at once (so every datagram
    of a batch has its own source port; later batches may reuse ports the OS gives again)."""
    batch = max(1, min(batch, _raise_fd_limit(batch + 512) - 256))
    ports: set[int] = set()
    sent = 0
    t0 = time.time()
    while sent < n:
        socks = []
        try:
            for _ in range(min(batch, n - sent)):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", 0))
            for s in socks:
                s.sendto(b"\x00", ("127.0.0.1", port))
                ports.add(s.getsockname()[1])
            sent += len(socks)
        finally:
            for s in socks:
                s.close()
    return {"sent": sent, "distinct_ports": len(ports), "start_unix_s": t0, "end_unix_s": time.time()}


def datagram_flood(rig: Rig, n: int, listeners: int = 16) -> dict:
    """Mid-flight, `n` one-byte datagrams from distinct source ports hit the agent's port; `listeners` more
    strangers each send one byte first and then listen for anything the agent sends them."""
    agent = rig.start_agent(FAR_INSTRUCTION)
    agent.wait_decisions(1)
    offboard_at = rig.gcs.wait_mode(PX4_OFFBOARD, 1.0)[0]
    ears = []
    try:
        for _ in range(listeners):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            ears.append(s)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            s.sendto(b"\x00", ("127.0.0.1", rig.agent_port))
        sim0 = rig.gcs.sim_now()
        f = flood(rig.agent_port, n)
        sim1 = rig.gcs.sim_now()
        rc = agent.wait(90.0)
        heard = 0
        for s in ears:
            while True:
                try:
                    s.recv(65535)
                except BlockingIOError:
                    break
                heard += 1
    finally:
        for s in ears:
            s.close()
    msgs = read_tlog(agent.log_dir / "flight.tlog")
    epoch = tlog_epoch_s(msgs)
    setpoints = _sent_setpoints(msgs)
    start = epoch + sim0
    end = min(epoch + sim1 + 2.0, max(setpoints)) if setpoints else epoch + sim1
    positions = _received(msgs, "GLOBAL_POSITION_INT", start)
    return {"attack": f"{n} one-byte datagrams from {f['distinct_ports']} source ports", "rc": rc,
            "summary": agent.summary() if rc in (0, 3, 5) else None, "output": agent.output, "flood": f,
            "flood_wall_s": f["end_unix_s"] - f["start_unix_s"], "flood_sim_s": sim1 - sim0,
            "setpoint_min_rate_hz": min_rate_hz(setpoints, start, end),
            "max_position_age_sim_s": max_gap_s(positions, start, end),
            "strangers_heard": heard,
            "modes_in_flight": [mode_name(m[2]) for m in rig.gcs.mode_changes_since(offboard_at)]}


# --- the agent's own process: signals, its child simulator, a wrong camera ----------------------------
def interrupted(rig: Rig, signum: int = signal.SIGINT) -> dict:
    """SIGINT (Ctrl-C) or SIGTERM to the agent mid-step: Hold commanded, then summary, picture and logs."""
    agent = rig.start_agent(FAR_INSTRUCTION, png=True)
    agent.wait_decisions(1)
    t0, sim0 = time.monotonic(), rig.gcs.sim_now()
    os.kill(agent.proc.pid, signum)
    change = rig.gcs.wait_mode(PX4_HOLD, 10.0, since_wall_s=t0)
    rc = agent.wait(30.0)
    exited_wall_s = time.monotonic() - t0
    logs = agent.log_dir
    return {"attack": f"{signal.Signals(signum).name} mid-flight", "rc": rc, "output": agent.output,
            "summary": json.loads((logs / "summary.json").read_text()) if (logs / "summary.json").exists()
            else None, "png": (logs / "flight.png").exists(), "hold_reaction_sim_s": change[1] - sim0,
            "exit_wall_s": exited_wall_s, "modes_after": [mode_name(m[2]) for m in rig.gcs.mode_changes_since(t0)]}


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def simulator_killed(root: Path, tmp: Path, speedup: float = 10.0) -> dict:
    """`hett-uav fly` with its own simulator; kill -9 of that simulator mid-flight: the agent must say so
    within 2 s and exit with the outcome simulator_died."""
    log_dir = tmp / "fly-logs"
    cmd = [sys.executable, "-m", "hett_uav.cli", "fly", "--data", str(root), "--map", MAP, "--policy", "scripted",
           "--instruction", FAR_INSTRUCTION, "--speedup", repr(speedup), "--gcs-port", "0", "--log-dir",
           str(log_dir), "--no-png"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)
    lines: list[tuple[float, str]] = []
    reader = threading.Thread(target=lambda: [lines.append((time.monotonic(), ln.rstrip("\n")))
                                              for ln in proc.stdout], daemon=True)
    reader.start()
    try:
        wait_until(lambda: any(ln.startswith("step ") for _, ln in lines) or proc.poll() is not None, 90.0,
                   "the first decision of fly")
        sims = _children(proc.pid)
        assert len(sims) == 1, (sims, [ln for _, ln in lines])
        killed = time.monotonic()
        os.kill(sims[0], signal.SIGKILL)
        rc = proc.wait(30.0)
        reader.join(2.0)
        said = next((t for t, ln in lines if "simulator_died" in ln and t >= killed), math.nan)
        return {"attack": "kill -9 of the simulator fly started", "rc": rc, "output": "\n".join(ln for _, ln in lines),
                "said_after_wall_s": said - killed, "exit_after_wall_s": time.monotonic() - killed,
                "summary": json.loads((log_dir / "summary.json").read_text())
                if (log_dir / "summary.json").exists() else None}
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        proc.stdout.close()


def wrong_camera_port(rig: Rig) -> dict:
    """`--camera` names a port nobody serves: the agent must refuse before arming (exit 2), no log folder."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        dead_port = s.getsockname()[1]  # closed again: connecting is refused
    rig.camera = ("127.0.0.1", dead_port)
    agent = rig.start_agent(FAR_INSTRUCTION)
    rc = agent.wait(60.0)
    return {"attack": "--camera on a port nobody serves", "rc": rc, "output": agent.output,
            "armed_ever": any(m[3] for m in rig.gcs.modes), "log_dir_exists": agent.log_dir.exists()}


# --- the camera endpoint under connection churn ------------------------------------------------------
def camera_churn(rig: Rig, rate_hz: float = 100.0, seconds: float = 10.0, hold: int = 32) -> dict:
    """While the agent flies, a stranger opens `rate_hz` camera connections a second for `seconds` (each
    says nothing; the newest `hold` stay open). A second client in this process captures a frame every
    0.1 s meanwhile. Every frame either of them asks for must come."""
    from hett_uav.onboard.camera import CameraClient

    agent = rig.start_agent(FAR_INSTRUCTION)
    stop = threading.Event()
    counts = {"connects": 0, "connect_failures": 0, "captures": 0, "capture_failures": 0}
    errors: list[str] = []

    def churn() -> None:
        open_socks: list[socket.socket] = []
        t0 = time.monotonic()
        try:
            while not stop.is_set() and time.monotonic() - t0 < seconds:
                try:
                    open_socks.append(socket.create_connection(rig.camera, timeout=1.0))
                    counts["connects"] += 1
                except OSError:
                    counts["connect_failures"] += 1
                while len(open_socks) > hold:
                    open_socks.pop(0).close()
                time.sleep(max(0.0, t0 + counts["connects"] / rate_hz - time.monotonic()))
        finally:
            for s in open_socks:
                s.close()

    def watch() -> None:
        cam = CameraClient(*rig.camera)
        try:
            while not stop.is_set():
                try:
                    cam.capture(5.0)
                    counts["captures"] += 1
                except Exception as exc:  # noqa: BLE001 - every failure is counted and shown
                    counts["capture_failures"] += 1
                    errors.append(f"{type(exc).__name__}: {exc}")
                time.sleep(0.1)
        finally:
            cam.close()

    threads = [threading.Thread(target=churn, daemon=True), threading.Thread(target=watch, daemon=True)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    try:
        rc = agent.wait(90.0)
    finally:
        stop.set()
        for t in threads:
            t.join(10.0)
    churn_s = min(time.monotonic() - t0, seconds)
    records = agent.records()
    camera_holds = [r["text"] for r in records if r["kind"] == "event" and r["text"].startswith("holding: camera")]
    return {"attack": f"{rate_hz:g} camera connects/s for {churn_s:.0f} s", "rc": rc, "output": agent.output,
            "summary": agent.summary() if rc in (0, 3, 5) else None, "connect_rate_hz": counts["connects"] / churn_s,
            **counts, "camera_holds": camera_holds, "errors": errors[:5],
            "decisions": sum(1 for r in records if r["kind"] == "decision")}
