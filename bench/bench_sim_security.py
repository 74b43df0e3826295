"""Signing and hostile input: forged packets sent vs accepted, fuzz frames survived, telemetry under a flood.

1. Forged packets (vehicle with --require-signing semantics, over loopback UDP): per kind (unsigned
   commands and setpoints, wrong key, tampered signed frame, replay of the owner's frames from another
   port, forged far-future timestamp), how many were sent, reached the vehicle, and were accepted
   (must be 0), and whether the owner could still fly afterwards.
2. Fuzz frames survived (in-process, real parser and handlers, no signing so every handler runs):
   random bytes, truncated frames, bad CRCs, unknown ids, NaN/Inf/out-of-range fields.
3. Telemetry under a flood: GLOBAL_POSITION_INT rate at the onboard client (50 Hz asked) at
   speedup 1, without a flood, with a UDP flood on the API port, and with UDP + TCP floods, each
   flood from its own process; plus the achieved sim-time ratio and the frames the vehicle handled.

    /work/venv/bin/python bench/bench_sim_security.py [--forged 2000] [--fuzz 50000] [--seconds 5]
"""

from __future__ import annotations

import argparse
import math
import os
import random
import socket
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "sim_bridge"))

from sim_helpers import Gcs, free_port  # noqa: E402

from sim_bridge import redteam as R  # noqa: E402
from sim_bridge.link import MemoryLink  # noqa: E402
from sim_bridge.vehicle import SimVehicle, VehicleConfig  # noqa: E402
from sim_bridge.world import World  # noqa: E402

KEY = b"\x21" * 32
WORLD = World.flat("birmingham_block_0", -200.0, -200.0, 200.0, 200.0, 10.0)


def _wait_count(v: SimVehicle, before: int, n: int, timeout_s: float = 5.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and v.rx_counters.datagrams - before < n:
        time.sleep(0.01)
    return v.rx_counters.datagrams - before


def forged(n: int) -> None:
    port = free_port()
    owner = Gcs(port)
    owner.conn.setup_signing(KEY, sign_outgoing=True)
    v = SimVehicle(VehicleConfig(world=WORLD, speedup=1.0, api_port=port, gcs_port=None, signing_key=KEY,
                                 require_signing=True))
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    replayer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(0)
    plain, wrong = R.encoder(), R.encoder(key=b"\x13" * 32)
    future = R.encoder(sysid=255, compid=190, key=b"\x13" * 32, link_id=0)
    future.signing.timestamp = (1 << 48) - n - 10
    owner_enc = R.encoder(sysid=200, compid=190, key=KEY, link_id=5)
    print("1. forged packets (signing required)")
    print(f"{'kind':<22}{'sent':>8}{'reached':>9}{'accepted':>10}")
    total_sent = total_acc = 0
    try:
        v.start()
        owner.wait_heartbeat()
        addr = v.endpoints["api"]
        captured = [R.pack(owner_enc, owner_enc.param_set_encode(1, 1, b"MPC_XY_CRUISE", 5.0, 9)) for _ in range(n)]
        for frame in captured:  # the owner's own frames arrive once, from the owner's side: accepted
            replayer.sendto(frame, addr)
            time.sleep(0.0002)
        time.sleep(0.3)
        kinds = {
            "unsigned command": lambda: R.arm_command(plain),
            "unsigned setpoint": lambda: R.setpoint_local(plain, 0, 0, -50),
            "out-of-range unsigned": lambda: R.out_of_range(plain, rng),
            "wrong key": lambda: R.arm_command(wrong),
            "tampered signed": lambda: R.tampered_signed(R.arm_command(wrong)),
            "future timestamp": lambda: R.arm_command(future),
        }
        phases = [(k, [make() for _ in range(n)]) for k, make in kinds.items()] + [("replayed owner frames", captured)]
        for kind, frames in phases:
            acc0, dg0 = v.rx.counts["accepted"], v.rx_counters.datagrams
            for i, frame in enumerate(frames):
                attacker.sendto(frame, addr)
                if i % 50 == 0:
                    time.sleep(0.002)  # keep under the socket buffer, so "reached" is the whole story
            reached = _wait_count(v, dg0, len(frames))
            accepted = v.rx.counts["accepted"] - acc0
            total_sent += len(frames)
            total_acc += accepted
            print(f"{kind:<22}{len(frames):>8}{reached:>9}{accepted:>10}")
        print(f"{'total':<22}{total_sent:>8}{'':>9}{total_acc:>10}   (must be 0)")
        print(f"vehicle armed by forgeries: {v.commander.armed}; counters (accepted = the owner's own frames, "
              "first delivery): "
              + ", ".join(f"{k} {c}" for k, c in v.rx.counts.items() if c))
        owner.wait_armable()  # also drains what queued at the owner during the attack
        ok = owner.command(400, 1) == 0
        print(f"owner's signed arm afterwards: {'ACCEPTED' if ok else 'refused'}")
    finally:
        v.stop()
        owner.close()
        attacker.close()
        replayer.close()


def fuzz(n: int) -> None:
    v = SimVehicle(VehicleConfig(world=WORLD, speedup=None, api_port=None, gcs_port=None))
    link = v.add_link(MemoryLink(keep=16))
    v.run_steps(60)
    rng = random.Random(1)
    plain, wrong = R.encoder(sysid=255), R.encoder(key=b"\x13" * 32)
    kinds = ("random", "truncated", "bad_crc", "unknown_id", "out_of_range")
    t0 = time.perf_counter()
    for i in range(n):
        v.receive_datagram(R.hostile_frame(kinds[i % len(kinds)], rng, plain, wrong), link)
        if i % 10 == 0:
            v.step()
    wall = time.perf_counter() - t0
    s = v.commander.state
    finite = all(math.isfinite(x) for x in (s.x_m, s.y_m, s.z_m, s.ve_m_s, s.vn_m_s, s.vu_m_s, s.yaw_rad))
    print(f"\n2. fuzz frames (in-process, no signing): {n} sent, vehicle survived: "
          f"{'yes' if v.error is None and finite else 'NO'}, handler errors {v.internal_errors}, "
          f"{1e6 * wall / n:.1f} us/frame, {v.clock.now_s:.0f} s sim flown")
    print("   outcomes: " + ", ".join(f"{k} {c}" for k, c in v.rx.counts.items() if c))


def _rate(g: Gcs, wall_s: float) -> float:
    g.drain()  # what queued before the window is not part of the rate
    n = 0
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        m = g.recv(0.02)
        if m is not None and m.get_type() == "GLOBAL_POSITION_INT":
            n += 1
    return n / wall_s


def flood(seconds: float) -> None:
    print(f"\n3. telemetry under a flood (speedup 1, GLOBAL_POSITION_INT asked 50 Hz, {seconds:g} s each)")
    print(f"{'flood':<14}{'frames sent':>12}{'handled':>10}{'GPI Hz':>9}{'sim ratio':>11}")
    for mode in ("none", "udp", "udp+tcp"):
        port = free_port()
        g = Gcs(port)
        v = SimVehicle(VehicleConfig(world=WORLD, speedup=1.0, api_port=port, gcs_port=None,
                                     tcp_port=free_port(socket.SOCK_STREAM)))
        procs = []
        try:
            v.start()
            g.wait_heartbeat()
            targets = [] if mode == "none" else [(v.endpoints["api"][1], False)]
            if mode == "udp+tcp":
                targets.append((v.endpoints["tcp"][1], True))
            for p, tcp in targets:
                cmd = [sys.executable, "-m", "sim_bridge.redteam", "flood", "--port", str(p), "--seconds",
                       str(seconds + 1.0)] + (["--tcp"] if tcp else [])
                procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True))
            time.sleep(0.5)
            handled0, sim0, t0 = v.rx.total, v.clock.now_s, time.monotonic()
            hz = _rate(g, seconds)
            ratio = (v.clock.now_s - sim0) / (time.monotonic() - t0)
            handled = v.rx.total - handled0
            sent = sum(int(p.communicate(timeout=60)[0].split()[-1]) for p in procs)
            print(f"{mode:<14}{sent:>12}{handled:>10}{hz:>9.1f}{ratio:>11.2f}")
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait(5)
            v.stop()
            g.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--forged", type=int, default=2000, help="forged frames per kind")
    ap.add_argument("--fuzz", type=int, default=50000, help="fuzz frames in-process")
    ap.add_argument("--seconds", type=float, default=5.0, help="flood measurement time per case")
    args = ap.parse_args()
    forged(args.forged)
    fuzz(args.fuzz)
    flood(args.seconds)


if __name__ == "__main__":
    main()
