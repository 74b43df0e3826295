"""Failsafe reaction time per fault: sim seconds from the fault to the vehicle's mode change or the agent's hold.

Each fault is the scenario the reliability tests fly (tests/reliability/scenarios.py): a `hett-uav sim`
vehicle started on its own, the agent (`hett-uav fly --connect`, scripted policy, so the figures measure the
fault paths, not the network) in another process, a ground station on the GCS port timing the vehicle's
mode changes. Sim times come from the vehicle's time_boot_ms, extrapolated at the speedup, so they carry
about one telemetry period (0.2 s sim on the GCS link) of uncertainty.

    python bench/bench_reliability_agent.py [--repeat 3] [--speedup 10] [--only kill_hold,low_battery]

What each figure is (the vehicle's parameters set the expectation):
  kill_*        SIGKILL of the agent -> the vehicle leaves Offboard (COM_OF_LOSS_T = 1 s, then COM_OBL_RC_ACT)
  link_resume   both directions dropped 5 s -> the agent holds (its 1 s telemetry-freshness rule), then resumes
  link_land     telemetry dropped for good -> the agent commands Land after --link-loss-s 3 s
  camera_late   3 frames 4 s late -> the agent refuses each (round trip > 1 s) and retakes; time after delivery
  camera_lost   every frame lost -> the agent holds at once, ends in Hold after 10 tries (0.5 s apart)
  takeover      Hold from the ground station -> the vehicle's mode change; the agent stops commanding
  fence_*       a raw setpoint beyond the geofence -> GF_ACTION at the fence crossing
  low_battery   BAT_CRIT_THR raised above the charge -> COM_LOW_BAT_ACT (Return)
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

from _common import median_min_max, reliability_modules, repeat_on_rigs


def _faults(S):
    """name -> (rig options, run(rig) -> (reaction_sim_s, what reacted, note))."""
    def kill(action):
        def run(rig):
            r = S.agent_killed(rig, action)
            return r["reaction_sim_s"], f"vehicle -> {r['mode']}", f"max {r['max_from_kill_m']:.1f} m from kill point"
        return {"params": {"COM_OBL_RC_ACT": action}}, run

    def link_resume(rig):
        r = S.link_lost_and_back(rig)
        return r["hold_reaction_sim_s"], "agent holds", f"outcome {r['summary']['outcome']}"

    def link_land(rig):
        r = S.link_lost_for_good(rig, 3.0)
        return r["reaction_sim_s"], "vehicle -> LAND", "agent gave up after --link-loss-s 3"

    def camera_late(rig):
        r = S.camera_late(rig)
        return r["hold_reaction_sim_s"], "agent retakes", (f"{r['stale_events']} stale frames refused, oldest "
                                                           f"decided on {max(r['frame_ages_sim_s']):.2f} s")

    def camera_lost(rig):
        r = S.camera_missing(rig)
        return r["hold_reaction_sim_s"], "agent holds", (f"{r['camera_holds']} tries, Hold (camera_lost) "
                                                         f"{r['give_up_sim_s']:.1f} s after the first loss")

    def takeover(rig):
        r = S.operator_takeover(rig)
        return r["reaction_sim_s"], "vehicle -> HOLD", (f"agent stopped {r['agent_stop_sim_s']:.2f} s after; "
                                                        f"{r['setpoints_after']} setpoints after")

    def fence(action):
        def run(rig):
            r = S.fence_breach_raw(rig, action)
            past_m = r["max_x_m"] - r["fence_x_m"]
            return r["reaction_sim_s"], f"vehicle -> {r['mode']}", f"max {past_m:.1f} m past fence"
        return {"start": (1200.0, 2120.0, 0.0), "params": {"GF_ACTION": action}}, run

    def low_battery(rig):
        r = S.low_battery(rig)
        return r["reaction_sim_s"], "vehicle -> RTL", r["text"]

    return {
        "kill_hold": kill(5), "kill_land": kill(4), "kill_return": kill(3),
        "link_resume": ({"relay": True, "params": {"COM_OF_LOSS_T": 10.0}}, link_resume),
        "link_land": ({"relay": True}, link_land),
        "camera_late": ({"camera_relay": True}, camera_late),
        "camera_lost": ({"camera_relay": True}, camera_lost),
        "takeover": ({}, takeover),
        "fence_hold": fence(2), "fence_return": fence(3),
        "low_battery": ({"params": {"SIM_BAT_START": 0.45}}, low_battery),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--speedup", type=float, default=10.0)
    ap.add_argument("--only", default=None, help="comma-separated fault names")
    args = ap.parse_args()

    reliability_modules()
    import harness
    import scenarios as S

    harness.SPEEDUP = S.SPEEDUP = args.speedup
    faults = _faults(S)
    names = args.only.split(",") if args.only else list(faults)
    print(f"failsafe reaction, sim seconds (speedup {args.speedup:g}, {args.repeat} runs each)")
    print(f"{'fault':<13} {'reacts':<16} {'median':>7} {'min':>6} {'max':>6}  note")
    with tempfile.TemporaryDirectory(prefix="bench-reliability-") as tmp:
        root = harness.tinycity.make_tiny_city(Path(tmp) / "city")
        for name in names:
            opts, run = faults[name]
            results = repeat_on_rigs(Path(tmp), name, args.repeat,
                                     lambda work, o=opts: harness.Rig(root, work, speedup=args.speedup, **o),
                                     lambda rig, work, f=run: f(rig))
            times, what, note = [], "", ""
            for r in results:
                t, what, note = (math.nan, "FAILED", r) if isinstance(r, str) else r
                times.append(t)
            print(f"{name:<13} {what:<16} {median_min_max(times)}  {note}", flush=True)


if __name__ == "__main__":
    main()
