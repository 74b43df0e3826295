"""Faults in flight, one function each: set the fault up on a Rig, inject it, measure what happened.

Each returns a dict of measurements (sim seconds, metres, counts); the tests assert on them and
`bench/bench_reliability_agent.py` prints them. Reaction times are sim seconds from the fault to the
vehicle's mode change (seen by the ground station) or to the agent's hold (its decision log).
"""

from __future__ import annotations

import math
import threading
import time

from harness import (
    FAR_INSTRUCTION,
    GEO,
    GROUND_M,
    MAP,
    PX4_HOLD,
    PX4_LAND,
    PX4_OFFBOARD,
    PX4_RTL,
    SPEEDUP,
    START,
    X_MAX,
    X_MIN,
    Y_MAX,
    Y_MIN,
    Rig,
    Sample,
    horizontal_m,
    mode_name,
    read_tlog,
    wait_until,
)

OBL_ACTIONS = {5: PX4_HOLD, 4: PX4_LAND, 3: PX4_RTL}  # COM_OBL_RC_ACT -> the mode it fails safe to
HOME = Sample(0.0, 0.0, START[0], START[1], GROUND_M)


def home_of(rig: Rig) -> Sample:
    """Where the vehicle armed (its home): the rig's start pose on the ground."""
    return Sample(0.0, 0.0, rig.start[0], rig.start[1], GROUND_M)


def _settle(rig: Rig, since_wall_s: float, sim_s: float) -> list[Sample]:
    """Samples from `since_wall_s` until `sim_s` more sim seconds have passed."""
    rig.gcs.wait_sim_s(rig.gcs.sim_now() + sim_s)
    return rig.gcs.samples_since(since_wall_s)


def _wait_disarmed(rig: Rig, since_wall_s: float, timeout_wall_s: float):
    def disarmed():
        return next((m for m in rig.gcs.mode_changes_since(since_wall_s) if not m[3]), None)
    return wait_until(disarmed, timeout_wall_s, "the vehicle to land and disarm")


def agent_killed(rig: Rig, obl_action: int) -> dict:
    """SIGKILL the agent mid-step; the vehicle's offboard-loss failsafe (COM_OBL_RC_ACT) must act."""
    agent = rig.start_agent(FAR_INSTRUCTION)
    agent.wait_decisions(1)
    time.sleep(0.1)  # mid-step: the vehicle is flying towards the first 50 m step
    at_kill = rig.gcs.last()
    sim_kill = rig.gcs.sim_now()
    agent.kill9()
    want = OBL_ACTIONS[obl_action]
    change = rig.gcs.wait_mode(want, 10.0, since_wall_s=agent.killed_wall_s)
    out = {"fault": f"agent SIGKILL (COM_OBL_RC_ACT={obl_action})", "mode": mode_name(change[2]),
           "reaction_sim_s": change[1] - sim_kill, "at_kill": at_kill, "change": change,
           "failsafe_text": rig.gcs.wait_text("offboard signal lost", 5.0, agent.killed_wall_s)[2]}
    if want == PX4_HOLD:
        after = _settle(rig, change[0], 10.0)
    elif want == PX4_LAND:
        _wait_disarmed(rig, change[0], 30.0)
        after = rig.gcs.samples_since(change[0])
    else:
        wait_until(lambda: horizontal_m(rig.gcs.last(), HOME) < 3.0, 30.0, "the vehicle back over home")
        after = rig.gcs.samples_since(change[0])
    out["samples_after"] = after
    out["max_from_kill_m"] = max(horizontal_m(s, at_kill) for s in after)
    out["max_from_home_m"] = max(horizontal_m(s, HOME) for s in after)
    out["modes_after"] = [mode_name(m[2]) for m in rig.gcs.mode_changes_since(change[0])]
    out["tlog"] = read_tlog(agent.log_dir / "flight.tlog")
    from hostile import tlog_epoch_s  # the .tlog is stamped in vehicle time: map the kill onto it

    out["killed_log_s"] = tlog_epoch_s(out["tlog"]) + sim_kill
    out["records"] = agent.records()  # strict: every line must parse
    out["killed_unix_s"] = agent.killed_unix_s
    return out


def operator_takeover(rig: Rig) -> dict:
    """The operator switches the vehicle to Hold from the ground station while the agent flies."""
    agent = rig.start_agent(FAR_INSTRUCTION)
    agent.wait_decisions(1)
    t_cmd, unix_cmd, sim_cmd = time.monotonic(), time.time(), rig.gcs.sim_now()
    rig.gcs.set_mode(PX4_HOLD)
    change = rig.gcs.wait_mode(PX4_HOLD, 5.0, since_wall_s=t_cmd)
    rc = agent.wait(30.0)
    after = _settle(rig, change[0], 5.0)
    msgs = read_tlog(agent.log_dir / "flight.tlog")
    from hostile import tlog_epoch_s  # the .tlog is stamped in vehicle time: map the command onto it

    log_cmd = tlog_epoch_s(msgs) + sim_cmd
    seen = next(i for i, m in enumerate(msgs) if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                and m.custom_mode == PX4_HOLD and m._timestamp >= log_cmd - 0.1)
    sent_after = [m.get_type() for m in msgs[seen + 1:] if m.get_srcComponent() == 191]
    records = agent.records()
    stop_event = next((r for r in records if r["kind"] == "event" and "operator took control" in r["text"]), None)
    return {"fault": "operator takeover (Hold from the GCS)", "rc": rc, "summary": agent.summary(),
            "output": agent.output, "reaction_sim_s": change[1] - sim_cmd,
            "agent_stop_sim_s": (stop_event["wall_time_s"] - unix_cmd) * SPEEDUP if stop_event else math.nan,
            "setpoints_after": sum(1 for t in sent_after if t.startswith("SET_POSITION_TARGET")),
            "commands_after": sum(1 for t in sent_after if t in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE")),
            "modes_after": [mode_name(m[2]) for m in rig.gcs.mode_changes_since(change[0])],
            "max_drift_m": max(horizontal_m(s, after[0]) for s in after)}


def camera_late(rig: Rig, n_late: int = 3, late_wall_s: float = 0.4) -> dict:
    """Frames 1..n_late arrive `late_wall_s` late (x speedup sim seconds): the agent must retake them."""
    rig.cam_relay.faults = {i: ("late", late_wall_s) for i in range(1, 1 + n_late)}
    agent = rig.start_agent(FAR_INSTRUCTION)
    rc = agent.wait(90.0)
    records = agent.records()
    decisions = [r for r in records if r["kind"] == "decision"]
    stale = [r for r in records if r["kind"] == "event" and "stale frame" in r["text"]]
    ages = [d["vehicle_time_s"] - d["frame_capture_time_s"] for d in decisions]
    first_late = next(t for i, f, t in rig.cam_relay.log if f != "ok")
    return {"fault": f"{n_late} camera frames {late_wall_s * SPEEDUP:g} s sim late", "rc": rc,
            "summary": agent.summary() if rc in (0, 3, 5) else None, "output": agent.output,
            "stale_events": len(stale), "decisions": decisions, "frame_ages_sim_s": ages,
            "requests": rig.cam_relay.requests, "modes": [mode_name(m[2]) for m in rig.gcs.modes],
            "hold_reaction_sim_s": (stale[0]["wall_time_s"] - first_late) * SPEEDUP - late_wall_s * SPEEDUP
            if stale else math.nan}


def camera_missing(rig: Rig) -> dict:
    """Every frame after the first is lost (connection dropped): the agent holds, then ends in Hold."""
    rig.cam_relay.faults = {0: "ok", 1: "ok"}  # the pre-arm check's frame and the first decision's
    rig.cam_relay.default_fault = "drop"
    agent = rig.start_agent(FAR_INSTRUCTION)
    rc = agent.wait(60.0)
    records = agent.records()
    holds = [r for r in records if r["kind"] == "event" and r["text"].startswith("holding: camera")]
    lost = next((r for r in records if r["kind"] == "event" and r["text"].startswith("camera_lost")), None)
    first_drop = next(t for i, f, t in rig.cam_relay.log if f == "drop")
    return {"fault": "camera frames missing", "rc": rc, "summary": agent.summary(), "output": agent.output,
            "camera_holds": len(holds), "decisions": [r for r in records if r["kind"] == "decision"],
            "mode_at_end": rig.gcs.mode, "lost_event": lost,
            "hold_reaction_sim_s": (holds[0]["wall_time_s"] - first_drop) * SPEEDUP if holds else math.nan,
            "give_up_sim_s": (lost["wall_time_s"] - first_drop) * SPEEDUP if lost else math.nan}


def link_lost_and_back(rig: Rig, outage_sim_s: float = 5.0) -> dict:
    """Both directions of the agent's link dropped for `outage_sim_s`; the vehicle's offboard-loss timeout is
    longer (the Rig's COM_OF_LOSS_T), so the agent must hold meanwhile and resume afterwards."""
    agent = rig.start_agent(FAR_INSTRUCTION)
    agent.wait_decisions(1)
    offboard_at = rig.gcs.wait_mode(PX4_OFFBOARD, 1.0)[0]
    relay = rig.udp_relay
    unix0, sim0 = time.time(), rig.gcs.sim_now()
    relay.drop_up = relay.drop_down = True
    rig.gcs.wait_sim_s(sim0 + outage_sim_s)
    relay.drop_up = relay.drop_down = False
    rc = agent.wait(90.0)
    records = agent.records()
    i_hold = next(i for i, r in enumerate(records) if r["kind"] == "event" and r["text"].startswith("holding:"))
    i_back = next(i for i, r in enumerate(records) if r["kind"] == "event" and "fresh again" in r["text"])
    return {"fault": f"link lost for {outage_sim_s:g} s sim and back", "rc": rc, "summary": agent.summary(),
            "output": agent.output, "hold_reaction_sim_s": (records[i_hold]["wall_time_s"] - unix0) * SPEEDUP,
            "decisions_while_lost": sum(1 for r in records[i_hold:i_back] if r["kind"] == "decision"),
            "hold_before_resume": i_hold < i_back,
            "modes_in_flight": [mode_name(m[2]) for m in rig.gcs.mode_changes_since(offboard_at)],
            "failsafe_texts": [t[2] for t in rig.gcs.texts if "Failsafe" in t[2]],
            "dropped": (relay.dropped_up, relay.dropped_down)}


def link_lost_for_good(rig: Rig, give_up_sim_s: float = 3.0) -> dict:
    """Telemetry (vehicle -> agent) lost for good with `--on-link-loss land`: after `--link-loss-s` the agent
    commands Land over the still-working uplink."""
    agent = rig.start_agent(FAR_INSTRUCTION, extra=["--on-link-loss", "land", "--link-loss-s", str(give_up_sim_s)])
    agent.wait_decisions(1)
    t0, sim0 = time.monotonic(), rig.gcs.sim_now()
    at_loss = rig.gcs.last()
    rig.udp_relay.drop_down = True
    change = rig.gcs.wait_mode(PX4_LAND, 20.0, since_wall_s=t0)
    rc = agent.wait(30.0)
    _wait_disarmed(rig, change[0], 40.0)
    after = rig.gcs.samples_since(change[0])
    return {"fault": f"telemetry lost for good (--on-link-loss land, --link-loss-s {give_up_sim_s:g})", "rc": rc,
            "summary": agent.summary(), "output": agent.output, "reaction_sim_s": change[1] - sim0,
            "max_from_loss_m": max(horizontal_m(s, at_loss) for s in after), "final_z_m": after[-1].z_m}


class _StopPolicy:
    """A stand-in policy whose first target lies far outside the map (east); it stops at the second step."""

    name = "fence-test policy (not HETT)"

    def __init__(self, beyond_m: float = 500.0):
        self.beyond_m = beyond_m
        self.calls = 0

    def reset(self, instruction, landmarks, *, frame=None) -> None:
        self.calls = 0

    def step(self, observation, pose):
        from hett_uav.policy.decision import Decision

        x, y, _, yaw = pose
        stop = self.calls >= 1
        target = (x, y) if stop else (X_MAX + self.beyond_m, y)
        self.calls += 1
        return Decision("stop" if stop else "coarse", target, (0.0, 0.0), target, GROUND_M + 50.0,
                                0.0 if not stop else yaw, 0.0, 1.0 if stop else 0.0, stop,
                                "progress" if stop else "", self.calls - 1)


def fence_clamped_by_agent(rig: Rig) -> dict:
    """A policy target 500 m outside the map: the agent's safety clamps it to the map bounds minus 5 m."""
    from hett_uav.citynav.mapinfo import MapBounds
    from hett_uav.onboard.agent import Agent, AgentConfig
    from hett_uav.onboard.camera import CameraClient
    from hett_uav.onboard.link import MavlinkVehicle
    from hett_uav.onboard.logs import FlightLogs
    from hett_uav.onboard.safety import SafetyLimits

    bounds = MapBounds(MAP, X_MIN, Y_MIN, X_MAX, Y_MAX, 2400, 2400, GROUND_M)
    logs = FlightLogs(rig.tmp / "fence-logs")
    vehicle = MavlinkVehicle(f"udpin:127.0.0.1:{rig.agent_port}", speedup=SPEEDUP, on_message=logs.tlog.on_message)
    camera = CameraClient(*rig.camera)
    try:
        agent = Agent(vehicle, camera, _StopPolicy(), GEO, SafetyLimits.for_map(bounds, GROUND_M), GROUND_M, logs,
                      AgentConfig(policy_name="fence-test"), print_fn=lambda text: None)
        t0 = time.monotonic()
        result = agent.fly("east, off the map", [], None)
    finally:
        camera.close()
        vehicle.close()
        logs.close()
    flown = rig.gcs.samples_since(t0)
    return {"fault": "policy target 500 m outside the map", "result": result,
            "max_x_m": max(s.x_m for s in flown), "fence_texts": [t[2] for t in rig.gcs.texts if "eofence" in t[2]],
            "limit_x_m": X_MAX - 5.0}


def fence_breach_raw(rig: Rig, gf_action: int) -> dict:
    """No agent: a raw offboard client streams a setpoint 200 m beyond the fence (map + SIM_GF_MARGIN 20 m).
    The vehicle must trigger GF_ACTION when it crosses the fence."""
    from hett_uav.onboard.link import LocalNedSetpoint, MavlinkVehicle

    fence_x = X_MAX + 20.0
    v = MavlinkVehicle(f"udpin:127.0.0.1:{rig.agent_port}", speedup=SPEEDUP)
    stop = threading.Event()
    try:
        v.wait_ready(30.0)
        v.set_param("MIS_TAKEOFF_ALT", 30.0)
        v.arm()
        v.takeoff()
        wait_until(lambda: (s := rig.gcs.last()) is not None and s.z_m > GROUND_M + 29.0, 30.0, "the climb")
        t = v.telemetry()
        sp = [LocalNedSetpoint(t.north_m, t.east_m, t.down_m, 0.0)]

        def stream():
            while not stop.is_set():
                v.send_setpoint(sp[0])
                time.sleep(1.0 / (20.0 * SPEEDUP))

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        time.sleep(1.5 / SPEEDUP)
        v.set_mode(PX4_OFFBOARD)
        rig.gcs.wait_mode(PX4_OFFBOARD, 5.0)
        t_go = time.monotonic()
        sp[0] = LocalNedSetpoint(t.north_m, t.east_m + (fence_x + 200.0 - START[0]), t.down_m, 0.0)
        want = {2: PX4_HOLD, 3: PX4_RTL, 5: PX4_LAND}[gf_action]
        change = rig.gcs.wait_mode(want, 30.0, since_wall_s=t_go)
        flown = wait_until(lambda: (f := rig.gcs.samples_since(t_go)) and f[-1].x_m > fence_x and f, 5.0,
                           "a position report beyond the fence")
        i_out = next(i for i, s in enumerate(flown) if s.x_m > fence_x)
        a, b = flown[i_out - 1], flown[i_out]
        crossed_sim_s = a.sim_s + (fence_x - a.x_m) / (b.x_m - a.x_m) * (b.sim_s - a.sim_s)
        text = rig.gcs.wait_text("eofence", 5.0, t_go)[2]
        if want == PX4_RTL:
            wait_until(lambda: horizontal_m(rig.gcs.last(), home_of(rig)) < 3.0, 30.0, "the vehicle back over home")
        else:
            rig.gcs.wait_sim_s(rig.gcs.sim_now() + 8.0)
        after = rig.gcs.samples_since(change[0])
    finally:
        stop.set()
        v.close()
    return {"fault": f"raw setpoint beyond the geofence (GF_ACTION={gf_action})", "mode": mode_name(change[2]),
            "reaction_sim_s": change[1] - crossed_sim_s, "text": text, "fence_x_m": fence_x,
            "max_x_m": max(s.x_m for s in after), "final": after[-1],
            "modes_after": [mode_name(m[2]) for m in rig.gcs.mode_changes_since(change[0])]}


def low_battery(rig: Rig) -> dict:
    """Mid-flight the ground station raises BAT_CRIT_THR above the charge left: COM_LOW_BAT_ACT (Return)."""
    agent = rig.start_agent(FAR_INSTRUCTION)
    agent.wait_decisions(1)
    t0, sim0 = time.monotonic(), rig.gcs.sim_now()
    at_fault = rig.gcs.last()
    rig.gcs.set_param("BAT_CRIT_THR", 0.5)
    change = rig.gcs.wait_mode(PX4_RTL, 10.0, since_wall_s=t0)
    text = rig.gcs.wait_text("battery", 5.0, t0)[2]
    rc = agent.wait(30.0)
    wait_until(lambda: horizontal_m(rig.gcs.last(), HOME) < 3.0, 30.0, "the vehicle back over home")
    after = rig.gcs.samples_since(change[0])
    return {"fault": "battery critical (BAT_CRIT_THR raised mid-flight)", "rc": rc, "summary": agent.summary(),
            "output": agent.output, "reaction_sim_s": change[1] - sim0, "text": text,
            "max_from_home_m": max(horizontal_m(s, HOME) for s in after),
            "fault_from_home_m": horizontal_m(at_fault, HOME)}
