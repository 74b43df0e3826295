import math
import threading
import time

import pytest
from fakemap import GROUND_M

from hett_uav.citynav.navmap import NavFrame
from hett_uav.onboard.agent import Agent, AgentConfig, FlightError, Phase
from hett_uav.onboard.link import PX4_HOLD
from hett_uav.onboard.safety import RealVehicleError
from hett_uav.onboard.scripted import ScriptedPolicy

SQUARE = [[(250.0, 250.0), (270.0, 250.0), (270.0, 270.0), (250.0, 270.0)]]
FRAME = NavFrame(0.0, 400.0, GROUND_M)


class SlowPolicy(ScriptedPolicy):
    def __init__(self, delay_wall_s=0.0, on_step=None, **kw):
        super().__init__(**kw)
        self.delay_wall_s, self.on_step = delay_wall_s, on_step

    def step(self, observation, pose):
        if self.on_step is not None:
            self.on_step(self.calls)
        time.sleep(self.delay_wall_s)
        return super().step(observation, pose)


def make_agent(vehicle, camera, geo, limits, policy=None, **cfg):
    lines = []
    agent = Agent(vehicle, camera, policy or ScriptedPolicy(), geo, limits, GROUND_M,
                  config=AgentConfig(policy_name="test", **cfg), print_fn=lines.append)
    return agent, lines


def test_a_phase_move_the_agent_never_makes_is_refused(vehicle, camera, geo, limits):
    agent, _ = make_agent(vehicle, camera, geo, limits)
    agent._leave()  # on the ground there is nothing to leave
    assert agent.phase is Phase.GROUND and not agent.armed_once
    with pytest.raises(RuntimeError, match="ground -> offboard"):
        agent._enter(Phase.OFFBOARD)


def test_flies_to_the_goal_and_holds(vehicle, camera, geo, limits):
    agent, lines = make_agent(vehicle, camera, geo, limits)
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "arrived"
    assert vehicle.commands[:3] == ["param MIS_TAKEOFF_ALT=50", "arm", "takeoff"]
    assert vehicle.commands[-2:] == ["mode OFFBOARD", "mode HOLD"]
    x, y, z = r.final_xy_map
    assert abs(x - 260.0) < 5 and abs(y - 260.0) < 5 and z == pytest.approx(GROUND_M + 50.0, abs=1.0)
    assert [d["stage"] for d in r.decisions][-1] == "stop"
    assert all(d["step_distance_m"] <= 50.0 + 1e-6 for d in r.decisions)
    assert sum(ln.startswith("step ") for ln in lines) == len(r.decisions)
    assert any("stage coarse" in t for t in vehicle.statustexts)
    assert agent._phases == [Phase.GROUND, Phase.CLIMBING, Phase.STREAMING, Phase.OFFBOARD, Phase.LEAVING,
                             Phase.ENDED]


def test_policy_stopping_on_its_step_budget_is_a_step_limit_not_an_arrival(vehicle, camera, geo, limits):
    """The policy's own stop with reason max_steps (HETT's 20-move cap) ends the flight as step_limit."""
    policy = ScriptedPolicy(max_step_m=10.0, max_steps=2)
    agent, lines = make_agent(vehicle, camera, geo, limits, policy=policy)
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.decisions[-1]["stop"] and r.decisions[-1]["reason"] == "max_steps"
    assert r.outcome == "step_limit"
    assert r.goal_xy_map == pytest.approx((260.0, 260.0)) and r.goal_distance_m > 100.0
    assert any("step limit reached: holding" in ln for ln in lines)


def test_operator_mode_change_during_takeoff_is_a_takeover(vehicle, camera, geo, limits):
    """An operator who switches to Position while the vehicle climbs keeps it: no Offboard afterwards."""
    from hett_uav.onboard.link import PX4_POSITION

    agent, lines = make_agent(vehicle, camera, geo, limits)
    threading.Timer(0.05, lambda: vehicle.operator_mode(PX4_POSITION)).start()
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "operator_takeover" and "during takeoff" in r.detail
    assert "mode OFFBOARD" not in vehicle.commands and r.steps == 0
    assert agent._phases == [Phase.GROUND, Phase.CLIMBING, Phase.ENDED]


def test_a_failsafe_mode_change_is_a_failsafe_not_an_operator(vehicle, camera, geo, limits):
    from hett_uav.onboard.link import PX4_RTL
    from hett_uav.onboard.outcomes import exit_code

    def on_step(i):
        if i == 1:
            vehicle.failsafe(PX4_RTL, "Failsafe: offboard lost, RTL")

    agent, _ = make_agent(vehicle, camera, geo, limits, policy=SlowPolicy(0.02, on_step, max_step_m=10.0))
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "failsafe" and "Failsafe: offboard lost" in r.detail and exit_code(r.outcome) == 5


def test_lands_on_arrival_when_asked(vehicle, camera, geo, limits):
    agent, _ = make_agent(vehicle, camera, geo, limits, on_arrival="land")
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "arrived" and vehicle.commands[-1] == "land"
    assert not vehicle.telemetry().armed


def test_goal_outside_the_map_is_clamped(vehicle, camera, geo, limits):
    policy = ScriptedPolicy(goal_xy_map=(900.0, 260.0), max_steps=12)
    agent, _ = make_agent(vehicle, camera, geo, limits, policy=policy)
    agent.fly("off the map", SQUARE, FRAME)
    assert any(d["clamped"] for d in agent.result.decisions)
    for _, sp in vehicle.setpoints:
        x, y, z = vehicle_xy(vehicle, geo, sp)
        assert limits.contains(x, y, z)


def vehicle_xy(vehicle, geo, sp):
    lat, lon, alt = vehicle.ned.ned_to_wgs84(sp.north_m, sp.east_m, sp.down_m)
    return geo.wgs84_to_xy(lat, lon, alt)


def test_operator_takeover_stops_commanding(vehicle, camera, geo, limits):
    def take_over(step):
        if step == 2:
            threading.Timer(0.01, vehicle.operator_mode, args=(PX4_HOLD,)).start()

    agent, lines = make_agent(vehicle, camera, geo, limits, policy=SlowPolicy(0.05, take_over))
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "operator_takeover" and "HOLD" in r.detail
    n = len(vehicle.setpoints)
    time.sleep(0.1)
    assert len(vehicle.setpoints) == n
    assert "mode HOLD" not in vehicle.commands  # the agent did not command anything after the takeover
    assert agent._phases[-2:] == [Phase.OFFBOARD, Phase.ENDED]  # never LEAVING: the operator has it
    assert any("operator took control" in t for t in vehicle.statustexts)


def test_stale_telemetry_holds_then_resumes(vehicle, camera, geo, limits):
    """Position telemetry frozen for 6 s (sim) after the first decision. All times are the fake vehicle's
    sim clock, so a loaded machine (a starved thread) changes how many setpoints go out, not what is checked."""
    frozen = {}
    judged = {}  # thread id -> sim time of the telemetry that thread last read (the streamer's guard)
    sent = []  # (sim time the guard judged, setpoint)
    telemetry, send_setpoint = vehicle.telemetry, vehicle.send_setpoint

    def telemetry_noted():
        t = telemetry()
        judged[threading.get_ident()] = t.vehicle_time_s
        return t

    def send_noted(sp):
        sent.append((judged.get(threading.get_ident(), -math.inf), sp))
        send_setpoint(sp)

    vehicle.telemetry, vehicle.send_setpoint = telemetry_noted, send_noted

    def unfreeze_after(sim_s):
        while vehicle._sim_s < frozen["on"] + sim_s:
            time.sleep(0.002)
        frozen["off"] = telemetry().vehicle_time_s
        vehicle.freeze_telemetry(False)

    calls = []

    def freeze(step):
        calls.append(telemetry().vehicle_time_s)
        if step == 1 and not frozen:
            vehicle.freeze_telemetry(True)
            frozen["on"] = vehicle._frozen_at
            frozen["ned"] = (vehicle._frozen.north_m, vehicle._frozen.east_m)
            threading.Thread(target=unfreeze_after, args=(6.0,), daemon=True).start()

    agent, lines = make_agent(vehicle, camera, geo, limits, policy=SlowPolicy(0.0, freeze))
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "arrived" and r.holds >= 1
    assert any("holding: position telemetry" in ln for ln in lines)
    # every setpoint judged on telemetry over 1 s (sim) old was the last fresh position, until it came back
    stale_from = frozen["on"] + limits.max_telemetry_age_s
    held = [sp for t, sp in sent if stale_from < t < frozen["off"]]
    assert len(held) > 10
    assert {(round(sp.north_m, 2), round(sp.east_m, 2)) for sp in held} == {tuple(round(v, 2) for v in frozen["ned"])}
    assert not [t for t in calls if frozen["on"] < t < frozen["off"]]  # no decision while stale
    assert [sp for t, sp in sent if t > frozen["off"]], "the flight went on after the telemetry came back"


def test_stale_frames_are_retaken_not_decided_on(vehicle, camera, geo, limits):
    arm = vehicle.arm

    def arm_then_stale():  # stale frames in flight, after the pre-arm frame (which was fresh)
        arm()
        camera.stale_for = 2

    vehicle.arm = arm_then_stale
    agent, lines = make_agent(vehicle, camera, geo, limits)
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "arrived"
    assert camera.captures == 1 + len(r.decisions) + 2
    assert sum("stale frame" in ln for ln in lines) == 2


def test_camera_that_stops_answering_in_flight_ends_in_hold(vehicle, camera, geo, limits):
    def broken(timeout_s=5.0):
        raise TimeoutError("no frame")

    arm = vehicle.arm

    def arm_then_break():
        arm()
        camera.capture = broken

    vehicle.arm = arm_then_break
    agent, _ = make_agent(vehicle, camera, geo, limits, max_frame_attempts=3)
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "camera_lost" and r.steps == 0
    assert vehicle.commands[-1] == "mode HOLD"


def test_no_camera_frame_refuses_before_arming(vehicle, camera, geo, limits):
    def broken(timeout_s=5.0):
        raise ConnectionRefusedError("connection refused")

    camera.capture = broken
    agent, _ = make_agent(vehicle, camera, geo, limits)
    with pytest.raises(FlightError, match="pre-arm check failed: no fresh camera frame.*refused.*nothing armed"):
        agent.fly("to the square", SQUARE, FRAME)
    assert "arm" not in vehicle.commands and not vehicle.setpoints and not agent.armed_once


def test_stale_camera_or_telemetry_or_no_landmark_refuses_before_arming(vehicle, camera, geo, limits):
    camera.stale_for = 10
    agent, _ = make_agent(vehicle, camera, geo, limits)
    with pytest.raises(FlightError, match="no fresh camera frame after 3 tries .stale frame"):
        agent.fly("to the square", SQUARE, FRAME)
    camera.stale_for = 0
    agent, _ = make_agent(vehicle, camera, geo, limits, require_landmarks=True)
    with pytest.raises(FlightError, match="grounded on no landmark"):
        agent.fly("to the square", [], FRAME)
    vehicle.freeze_telemetry(True)
    while vehicle.telemetry().position_age_s <= limits.max_telemetry_age_s:  # older than the freshness limit
        time.sleep(0.01)
    agent, _ = make_agent(vehicle, camera, geo, limits)
    with pytest.raises(FlightError, match="pre-arm check failed: position telemetry"):
        agent.prearm_checks("to the square", SQUARE, FRAME)
    assert "arm" not in vehicle.commands


def test_real_vehicle_is_never_armed(vehicle, camera, geo, limits):
    vehicle.is_simulator = False
    agent, _ = make_agent(vehicle, camera, geo, limits)
    with pytest.raises(RealVehicleError):
        agent.fly("to the square", SQUARE, FRAME)
    assert "arm" not in vehicle.commands and not vehicle.setpoints


def test_link_lost_for_good_lands_when_configured(vehicle, camera, geo, limits):
    def freeze(step):
        if step == 1:
            vehicle.freeze_telemetry(True)

    agent, lines = make_agent(vehicle, camera, geo, limits, policy=SlowPolicy(0.0, freeze), stale_give_up_s=5.0,
                              on_link_loss="land")
    r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "telemetry_lost"
    assert vehicle.commands[-1] == "land"


def test_error_mid_flight_leaves_the_vehicle_holding(vehicle, camera, geo, limits):
    class Broken(ScriptedPolicy):
        def step(self, observation, pose):
            if self.calls == 1:
                raise RuntimeError("network exploded")
            return super().step(observation, pose)

    agent, _ = make_agent(vehicle, camera, geo, limits, policy=Broken())
    with pytest.raises(RuntimeError, match="exploded"):
        agent.fly("to the square", SQUARE, FRAME)
    assert vehicle.commands[-1] == "mode HOLD" and not agent.streamer.running
