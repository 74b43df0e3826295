"""A long flight in-process, as fast as the CPU allows, sampling memory: does anything grow without bound?

`run_soak(sim_s)` boots a vehicle with a signed onboard link (50 Hz GLOBAL_POSITION_INT and the rest
of the onboard profile), takes off, and hovers in Offboard on setpoints fed at 20 Hz of sim time
through the real parser and signature check; once a sim second it also feeds a garbage datagram, and
every minute it uploads and flies a short mission. Python heap (tracemalloc, when
`trace`), process RSS and the interpreter's allocated block count are sampled every `sample_every_s`
of sim time. Used by tests/sim_bridge/test_sim_load.py (10 min) and
bench/bench_sim_soak.py (an hour or more).
"""

from __future__ import annotations

import gc
import random
import resource
import sys
import time
import tracemalloc
from dataclasses import dataclass, field

from hett_uav import px4
from sim_bridge import redteam as R
from sim_bridge.commander import Mode
from sim_bridge.link import MemoryLink
from sim_bridge.telemetry import GLOBAL_POSITION_INT
from sim_bridge.vehicle import SimVehicle, VehicleConfig
from sim_bridge.world import World

SOAK_KEY = b"\x5a" * 32
MISSION_ITEM_REACHED = 46


def rss_bytes() -> int:
    """Resident set size now (Linux /proc; elsewhere the peak from getrusage)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize()
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


@dataclass
class SoakReport:
    sim_s: float
    wall_s: float
    telemetry_sent: int
    position_msgs_per_sim_s: float
    #: (sim_s, traced heap bytes (0 when not tracing), RSS bytes, allocated blocks)
    samples: list[tuple[float, int, int, int]] = field(default_factory=list)
    rx: dict = field(default_factory=dict)
    armed_at_end: bool = False
    modes_flown: set = field(default_factory=set)
    mission_items_reached: int = 0

    def growth(self, after_sim_s: float) -> tuple[int, int, int]:
        """(heap bytes, RSS bytes, allocated blocks) growth from the first sample at or after `after_sim_s`."""
        first = next(s for s in self.samples if s[0] >= after_sim_s)
        last = self.samples[-1]
        return last[1] - first[1], last[2] - first[2], last[3] - first[3]


def _mission(owner, link, v: SimVehicle, rng: random.Random) -> None:
    lat, lon, _ = v.config.world.geo.xy_to_wgs84(*v.config.world.centre_xy, 0.0)
    items = [(lat + rng.uniform(-2e-4, 2e-4), lon + rng.uniform(-2e-4, 2e-4)) for _ in range(3)]
    v.receive_datagram(R.pack(owner, owner.mission_count_encode(1, 1, len(items), 0)), link)
    for seq, (la, lo) in enumerate(items):
        v.receive_datagram(R.pack(owner, owner.mission_item_int_encode(
            1, 1, seq, 6, 16, 0, 1, 0, 0, 0, float("nan"), int(la * 1e7), int(lo * 1e7), 8.0, 0)), link)


def run_soak(sim_s: float = 600.0, sample_every_s: float = 60.0, trace: bool = True) -> SoakReport:
    """Fly `sim_s` seconds of sim time unpaced; memory sampled every `sample_every_s`."""
    world = World.flat("birmingham_block_98", -200.0, -200.0, 200.0, 200.0, 10.0)
    v = SimVehicle(VehicleConfig(world=world, speedup=None, api_port=None, gcs_port=None, signing_key=SOAK_KEY,
                                 require_signing=True, params={"SIM_BAT_FLIGHT_S": 36000.0, "SIM_GPS_NOISE": 0.3,
                                                               "SIM_WIND_SPD": 2.0}))
    link = v.add_link(MemoryLink(keep=64))
    owner = R.encoder(sysid=255, compid=191, key=SOAK_KEY, link_id=1)
    rng = random.Random(0)
    steps_per_s = round(1.0 / v.clock.dt_s)
    setpoint_every = steps_per_s // 20
    report = SoakReport(sim_s, 0.0, 0, 0.0)
    gc.collect()
    if trace:
        tracemalloc.start()
    wall0 = time.monotonic()
    next_sample = 0.0
    gpi_sent = 0
    counting = link.mav.send

    def send_counting(msg, *a, **kw):
        nonlocal gpi_sent
        if msg.id == GLOBAL_POSITION_INT:
            gpi_sent += 1
        elif msg.id == MISSION_ITEM_REACHED:
            report.mission_items_reached += 1
        counting(msg, *a, **kw)

    link.mav.send = send_counting
    try:
        n_steps = int(round(sim_s * steps_per_s))
        def offboard():
            return R.pack(owner, owner.command_long_encode(1, 1, px4.MAV_CMD_DO_SET_MODE, 0,
                                                            *px4.OFFBOARD.do_set_mode_params(), 0, 0, 0, 0))

        def start():
            return R.pack(owner, owner.command_long_encode(1, 1, 300, 0, 0, 0, 0, 0, 0, 0, 0))

        for i in range(n_steps):
            now = v.clock.now_s
            cmd = v.commander
            if i % setpoint_every == 0:
                v.receive_datagram(R.setpoint_local(owner, rng.uniform(-20, 20), rng.uniform(-20, 20), -15.0), link)
            if i % steps_per_s == 0:
                report.modes_flown.add(cmd.mode.name)
                v.receive_datagram(R.random_bytes(rng), link)
                if not cmd.armed:
                    v.receive_datagram(R.arm_command(owner), link)
                    v.receive_datagram(R.takeoff_command(owner), link)
                elif not cmd.landed and (cmd.mode == Mode.HOLD or (cmd.mode == Mode.MISSION and cmd.mission_complete)):
                    v.receive_datagram(offboard(), link)
            if i % (steps_per_s * 60) == steps_per_s * 30 and cmd.armed and not cmd.landed:
                _mission(owner, link, v, rng)
                v.receive_datagram(start(), link)
            v.step()
            if now >= next_sample:
                next_sample += sample_every_s
                heap = tracemalloc.get_traced_memory()[0] if trace else 0
                report.samples.append((round(now, 3), heap, rss_bytes(), sys.getallocatedblocks()))
        gc.collect()
        heap = tracemalloc.get_traced_memory()[0] if trace else 0
        report.samples.append((round(v.clock.now_s, 3), heap, rss_bytes(), sys.getallocatedblocks()))
    finally:
        if trace:
            tracemalloc.stop()
    report.wall_s = time.monotonic() - wall0
    report.telemetry_sent = link.sent
    report.position_msgs_per_sim_s = gpi_sent / v.clock.now_s
    report.rx = dict(v.rx.counts)
    report.armed_at_end = v.commander.armed
    return report
