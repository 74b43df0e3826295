"""`hett-uav fly`: fly a vehicle to the goal a plain-language instruction describes.

With only `--instruction`, it starts the software vehicle (`hett-uav sim`) as a child process on the
default map of the built-in city and flies it; `--connect URL --camera URL` fly a vehicle that is already
running. The instruction is grounded on the map's landmarks before anything starts: no landmark found
-> an error and exit 2, nothing armed.

Exit status (hett_uav/onboard/outcomes.py): 0 the policy stopped and the vehicle holds / landed; 3 the
decision limit ran out; 4 an operator took over; 5 telemetry or camera lost; 2 a refused request (bad
input, no landmark, real vehicle). The summary line and summary.json name the end reason.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hett_uav.citynav.layout import episode_ref
from hett_uav.errors import EXIT_REFUSED, HettError
from hett_uav.onboard.outcomes import exit_code
from hett_uav.wire import SIGNING_ENV

SUCCESS_RADIUS_M = 20.0


def _start(text: str) -> tuple[float, float, float]:
    """`x,y` or `x,y,yaw_rad` (yaw 0 = facing east when left out)."""
    try:
        vals = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--start wants x,y[,yaw_rad] as numbers, got {text!r}") from None
    if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"--start wants two or three finite numbers x,y[,yaw_rad], got {text!r}")
    return (vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0 or not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def _speedup(text: str) -> float:
    if text.strip().lower() in ("max", "inf"):
        return math.inf
    return _positive(text)


class _RefuseKeyOnCommandLine(argparse.Action):
    """`--signing-key VALUE` is refused without echoing VALUE: a key on the command line is visible to every
    user in `ps` and lands in shell history. (Without this, argparse would take it as an abbreviation of
    --signing-key-file and print the key back in its error.)"""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} is refused: never put a signing key on the command line; "
                     f"use --signing-key-file FILE or ${SIGNING_ENV}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--instruction", help="where to go, in plain language (names a landmark of the map)")
    parser.add_argument("--data", default=None, help="CityNav data root (default: the built-in synthetic city)")
    parser.add_argument("--map", default=None, help="map name (default: the data root's default map)")
    parser.add_argument("--start", type=_start, default=None, metavar="X,Y[,YAW_RAD]",
                        help="start pose in xy_map of the simulator fly starts (yaw 0 = east if left out; "
                             "default: the map centre)")
    parser.add_argument("--episode", type=episode_ref, default=None, metavar="SPLIT:N",
                        help="fly the N-th episode of a split: its map, start and instruction, scored on its "
                             "target; 'demo' = the data root's demo episode (synth.json 'demo_episode', "
                             "else val_seen:0)")
    parser.add_argument("--policy", choices=("hett", "rule", "scripted"), default="hett",
                        help="hett (the checkpoint); rule: the training-free colour + height detector "
                             "(NOT HETT; the bar HETT must beat); or scripted: fly to the first grounded "
                             "landmark (NOT HETT; for testing the flight loop without a checkpoint)")
    parser.add_argument("--checkpoint", default=None, help="HETT checkpoint (default: the shipped one)")
    parser.add_argument("--memory", choices=("off", "model", "colour"), default=None,
                        help="HETT's grounding memory (policy/history.py): model = remember the peaks of its view "
                             "path's heatmap, colour = where the rule's colour + height detector saw the described "
                             "target, and return to them (default: the checkpoint's setting); the rule policy "
                             "with colour falls back to blobs seen on the way")
    parser.add_argument("--threads", type=int, default=1, metavar="N",
                        help="CPU threads for the policy (default 1: the other cores stay with the setpoint stream "
                             "and the simulator, whose offboard-loss timeout is K times shorter at speedup K)")
    parser.add_argument("--speedup", type=_speedup, default=None,
                        help="sim seconds per wall second of the simulator fly starts (default 5; 'max' = as fast "
                             "as the CPU allows); with --connect, the rate of a vehicle that does not announce its "
                             "own (SIM_SPEEDUP; default 1)")
    parser.add_argument("--lockstep", action=argparse.BooleanOptionalAction, default=None,
                        help="hold the vehicle's clock while the agent decides, so the flight is the same at any "
                             "speedup (default: on for the simulator fly starts, off with --connect, where it "
                             "needs --camera of a vehicle started with --lockstep)")
    parser.add_argument("--connect", default=None, metavar="URL",
                        help="MAVLink URL of a running vehicle, e.g. udpin:127.0.0.1:14540")
    parser.add_argument("--camera", default=None, metavar="URL",
                        help="camera endpoint tcp://127.0.0.1:PORT (`hett-uav sim` prints it)")
    parser.add_argument("--connect-timeout-s", type=_positive, default=60.0, metavar="S",
                        help="wall seconds to wait for the vehicle's heartbeat, position and home")
    parser.add_argument("--gcs-port", type=int, default=0,
                        help="UDP port the simulator fly starts sends ground-station telemetry to (0 = none, so "
                             "it never mixes with a vehicle a ground station already watches on 14550)")
    parser.add_argument("--json", action="store_true",
                        help="stdout carries only the summary JSON (one line); progress lines go to stderr")
    parser.add_argument("--on-arrival", choices=("hold", "land"), default="hold",
                        help="what to do where the policy stops")
    parser.add_argument("--on-link-loss", choices=("hold", "land"), default="hold",
                        help="after --link-loss-s of stale telemetry (the agent holds meanwhile): hold or land")
    parser.add_argument("--link-loss-s", type=_positive, default=30.0, help="sim seconds of stale telemetry "
                                                                            "before --on-link-loss acts")
    parser.add_argument("--log-dir", default=None, help="folder for flight.tlog, decisions.jsonl, summary.json, "
                                                        "flight.png (default: runs/fly-<UTC time>)")
    parser.add_argument("--allow-real-vehicle", action="store_true",
                        help="arm a vehicle that does not look like a simulator (a real aircraft)")
    parser.add_argument("--setpoint-rate", type=_positive, default=20.0,
                        help="setpoint stream rate, Hz of sim time (>= 10)")
    parser.add_argument("--setpoint-frame", choices=("local_ned", "global_int"), default="local_ned",
                        help="SET_POSITION_TARGET_LOCAL_NED or SET_POSITION_TARGET_GLOBAL_INT")
    parser.add_argument("--signing-key-file", default=None,
                        help=f"MAVLink 2 signing key file (64 hex digits or a passphrase); or set ${SIGNING_ENV}")
    parser.add_argument("--signing-key", nargs="?", action=_RefuseKeyOnCommandLine, help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulator fly starts")
    parser.add_argument("--no-png", action="store_true", help="skip the post-flight PNG")


@dataclass
class FlightPlan:
    """Everything resolved before the vehicle is touched."""

    root: Path
    map_name: str
    instruction: str
    landmarks: list  # GroundedLandmark or CityObject
    polygons: list
    bounds: object
    ground_level_m: float
    anchor: object
    start: tuple[float, float, float] | None
    target_xy: tuple[float, float] | None
    episode_label: str | None


def plan_flight(args) -> FlightPlan:
    """Resolve data, map, instruction, landmarks, bounds: every refusal happens here, before any link."""
    from hett_uav.citynav import cache
    from hett_uav.citynav.formats import load_map_objects
    from hett_uav.citynav.geo import default_anchor, load_anchors
    from hett_uav.citynav.layout import DataRoot
    from hett_uav.citynav.raster import map_bounds_for
    from hett_uav.errors import UnknownMapError
    from hett_uav.onboard.grounding import GroundedLandmark, ground_instruction

    root = cache.ensure_data(args.data)
    droot = DataRoot(root)
    start, target_xy, label, landmarks, ds = args.start, None, None, None, None
    instruction = args.instruction
    if args.episode is not None:
        from hett_uav.citynav.dataset import CityNavDataset

        ds = CityNavDataset(root)
        split, n, ep = ds.episode_at(*args.episode, map_name=args.map)
        map_name = ep.map_name
        x, y, _, yaw = ep.start_pose()
        start = start or (x, y, yaw)
        instruction = instruction or ds.instruction(ep)
        target_xy = tuple(ep.target_xy)
        label = f"{split}:{n} {ep.episode_id}"
        official = ds.landmarks_for(ep) if not args.instruction else []
        if official:
            landmarks = [GroundedLandmark(o.id, o.name, 100.0, "episode landmark phrase",
                                          tuple((float(p[0]), float(p[1])) for p in o.contour),
                                          tuple(float(v) for v in o.position[:3])) for o in official]
    else:
        map_name = args.map or cache.default_map_name(root)
    if not instruction or not instruction.strip():
        raise HettError("no instruction: pass --instruction \"...\" or --episode SPLIT:N")
    droot.require_map(map_name)
    # an episode's dataset keeps the objects.json it read (for the target, the phrases): one read per flight
    objects = ds.map_objects(map_name) if ds is not None else load_map_objects(droot.objects_path, map_name)
    if landmarks is None:
        landmarks = ground_instruction(instruction, objects, map_name)
    bounds = map_bounds_for(droot, map_name)
    if bounds is None:
        raise UnknownMapError(f"map {map_name!r} is in no bounds table ({droot.bounds_path} or the published one)")
    anchors = load_anchors(droot.anchors_path) if droot.anchors_path.exists() else None
    if start is not None and not (bounds.x_min <= start[0] <= bounds.x_max
                                  and bounds.y_min <= start[1] <= bounds.y_max):
        raise HettError(f"--start {start[0]:g},{start[1]:g} is outside {map_name} "
                        f"(x {bounds.x_min:g}..{bounds.x_max:g}, y {bounds.y_min:g}..{bounds.y_max:g})")
    return FlightPlan(root, map_name, instruction.strip(), landmarks, [list(lm.contour_xy) for lm in landmarks],
                      bounds, bounds.ground_level_m, default_anchor(map_name, anchors), start, target_xy, label)


@dataclass(frozen=True)
class PolicyRequest:
    """The policy a flight asked for, checked without loading it (no torch import): `fly` starts its
    simulator next and loads the network while the simulator loads its map."""

    kind: str  # hett, rule or scripted
    name: str  # HETT, rule or scripted (the agent's policy_name)
    label: str  # how logs and the summary name it
    checkpoint: Path | None = None
    threads: int = 1
    memory: str | None = None  # --memory: None = the checkpoint's, "off", "model" or "colour"


def policy_request(args) -> PolicyRequest:
    """Check `--policy`, `--threads` and `--checkpoint`; HettError (exit 2) before anything starts."""
    memory = getattr(args, "memory", None)
    if args.policy == "scripted":
        from hett_uav.onboard.scripted import NAME

        if memory is not None:
            raise HettError("--memory applies to --policy hett or rule, not scripted")
        return PolicyRequest("scripted", "scripted", NAME)
    if args.policy == "rule":
        from hett_uav.policy.rule import NAME as RULE_NAME

        if memory == "model":
            raise HettError("--memory model needs HETT's view path: the rule policy takes off or colour")
        return PolicyRequest("rule", "rule", RULE_NAME, memory=memory)
    from hett_uav.policy.shipped import default_checkpoint_path

    if args.threads < 1:
        raise HettError(f"--threads must be >= 1, got {args.threads}")
    path = args.checkpoint
    if path is None:
        path = default_checkpoint_path()
        if path is None:
            raise HettError("no shipped HETT checkpoint is installed; pass --checkpoint PATH "
                            "(or --policy scripted to test the flight loop without HETT)")
    if not Path(path).exists():
        raise HettError(f"checkpoint {path} does not exist")
    label = f"HETT ({path})" + (f", memory {memory}" if memory else "")
    return PolicyRequest("hett", "HETT", label, Path(path), args.threads, memory)


def load_requested_policy(req: PolicyRequest):
    """The policy object of a checked request (HETT: torch on `req.threads` threads, the checkpoint
    verified and loaded; CheckpointError if it is corrupt)."""
    if req.kind == "scripted":
        from hett_uav.onboard.scripted import ScriptedPolicy

        return ScriptedPolicy()
    if req.kind == "rule":
        from hett_uav.policy.rule import RuleConfig, RulePolicy

        return RulePolicy(RuleConfig(memory=req.memory == "colour"))
    import torch

    from hett_uav.policy import checkpoint as ck

    torch.set_num_threads(req.threads)
    if req.memory == "colour":
        from hett_uav.policy.rule import ColourDetector

        return ck.load_policy(req.checkpoint, detector=ColourDetector(), memory="detector")
    if req.memory in ("off", "model"):
        return ck.load_policy(req.checkpoint, memory=req.memory)
    return ck.load_policy(req.checkpoint)


def load_policy(args):
    """(policy object, its name, its label). The scripted policy says it is not HETT wherever it is named."""
    req = policy_request(args)
    return load_requested_policy(req), req.name, req.label


def signing_key(args) -> bytes | None:
    from hett_uav.wire import SigningKeyError, load_signing_key

    try:
        return load_signing_key(args.signing_key_file)
    except SigningKeyError as exc:
        raise SigningKeyError(f"--signing-key-file: {exc}" if args.signing_key_file else str(exc)) from None


def parse_camera_url(url: str) -> tuple[str, int]:
    import re

    m = re.fullmatch(r"tcp://([^:/]+):(\d+)/?", url.strip())
    if not m or not 0 < int(m.group(2)) < 65536:
        raise HettError(f"--camera wants tcp://HOST:PORT, got {url!r}")
    return m.group(1), int(m.group(2))


def summarise(plan: FlightPlan, result, policy_label: str, logs, speedup: float, lockstep: bool = False) -> dict:
    """The flight's summary.json: why it ended (the outcomes table), where, and how far from the goal."""
    from hett_uav.onboard.outcomes import END_REASONS

    s = {
        "outcome": result.outcome, "end_reason": END_REASONS.get(result.outcome, (0, "unknown outcome"))[1],
        "exit_code": exit_code(result.outcome), "detail": result.detail, "policy": policy_label,
        "map": plan.map_name, "instruction": plan.instruction, "episode": plan.episode_label,
        "landmarks": [{"id": lm.object_id, "name": lm.name, "score": lm.score} for lm in plan.landmarks],
        "steps": result.steps, "final_xy_map": result.final_xy_map, "final_wgs84": result.final_wgs84,
        "start_xy_map": result.start_xy_map, "path_length_m": round(result.path_length_m, 2),
        "goal_xy_map": getattr(result, "goal_xy_map", None),
        "goal_distance_m": _round(getattr(result, "goal_distance_m", None)),
        "sim_time_s": round(result.sim_time_s, 2) if math.isfinite(result.sim_time_s) else None,
        "wall_time_s": round(result.wall_time_s, 2), "speedup": "max" if math.isinf(speedup) else speedup,
        "lockstep": lockstep, "holds": result.holds,
        "vehicle": result.vehicle_class, "log_dir": str(logs.dir) if logs else None,
    }
    if plan.target_xy is not None and result.final_xy_map is not None:
        ne = math.hypot(result.final_xy_map[0] - plan.target_xy[0], result.final_xy_map[1] - plan.target_xy[1])
        osr = min(math.hypot(x - plan.target_xy[0], y - plan.target_xy[1]) for x, y in result.track_xy)
        s.update(target_xy_map=list(plan.target_xy), ne_m=round(ne, 2), success=ne <= SUCCESS_RADIUS_M,
                 oracle_success=osr <= SUCCESS_RADIUS_M)
    return s


def _round(v, nd: int = 2):
    return round(float(v), nd) if v is not None and math.isfinite(float(v)) else None


def png_caption(s: dict) -> list[str]:
    """The summary as short lines for the flight picture's side panel."""
    lines = [f"{s['map']}; ended: {s['outcome']} ({s['end_reason']})",
             f"{s['steps']} decisions, path {s['path_length_m']:.0f} m, sim {s['sim_time_s']} s"]
    if s.get("goal_distance_m") is not None:
        lines.append(f"{s['goal_distance_m']:.1f} m from the agent's goal")
    if s.get("ne_m") is not None:
        lines.append(f"{s['ne_m']:.1f} m from the target: " + ("success" if s["success"] else "not a success"))
    return lines


def summary_line(s: dict) -> str:
    """One line a pilot can trust: the end reason, steps, distance to the agent's goal (and to the target)."""
    final = s.get("final_xy_map")
    parts = [f"summary: {s['outcome']} ({s['end_reason']}"
             + (f": {s['detail']}" if s.get("detail") else "") + f") after {s['steps']} decisions"]
    parts.append("final " + (f"({final[0]:.1f}, {final[1]:.1f}, {final[2]:.1f})" if final else "unknown"))
    if s.get("goal_distance_m") is not None:
        parts.append(f"{s['goal_distance_m']:.1f} m from the agent's goal")
    if s.get("ne_m") is not None:
        ok = "success" if s["success"] else f"not a success (> {SUCCESS_RADIUS_M:g} m)"
        parts.append(f"{s['ne_m']:.1f} m from the episode's target: {ok}")
    parts.append(f"path {s['path_length_m']:.1f} m; sim {s['sim_time_s']} s, wall {s['wall_time_s']} s")
    parts.append(f"exit {s['exit_code']}")
    return "; ".join(parts)


def check_request(args) -> None:
    """Refuse contradictory flags before anything is read or started."""
    if args.instruction is None and args.episode is None:
        raise HettError("pass --instruction \"...\" (or --episode SPLIT:N)")
    if args.instruction is not None and args.episode is not None:
        raise HettError("--episode and --instruction conflict: an episode brings its own instruction "
                        "(and is scored on its target); pass one of them")
    if args.connect and not args.camera:
        raise HettError("--connect needs --camera tcp://HOST:PORT (the agent decides from camera frames)")
    if args.camera and not args.connect:
        raise HettError("--camera goes with --connect (without them, fly starts its own simulator)")
    if args.connect and args.start is not None:
        raise HettError("--start sets the pose of the simulator fly starts; it cannot move a running vehicle")
    if args.camera:
        parse_camera_url(args.camera)


def open_flight_logs(args, speedup: float):
    """The log folder of this flight (--log-dir, else runs/fly-<UTC time>): created here, in one place,
    after every refusal; `FlightLogs.discard` removes it again if nothing armed."""
    from hett_uav.onboard.logs import FlightLogs

    log_dir = Path(args.log_dir or Path("runs") / time.strftime("fly-%Y%m%d-%H%M%S", time.gmtime()))
    return FlightLogs(log_dir, speedup=speedup)


def run(args) -> int:
    from hett_uav.citynav.geo import MapGeo
    from hett_uav.citynav.navmap import NavFrame
    from hett_uav.onboard.agent import Agent, AgentConfig
    from hett_uav.onboard.logs import draw_flight_png
    from hett_uav.onboard.safety import SafetyLimits

    check_request(args)
    out = sys.stderr if args.json else sys.stdout  # --json: stdout carries the JSON summary only
    # the setpoint thread must get the GIL within ~1 ms while inference runs (Python's default is 5 ms;
    # at speedup 10 a 50 ms stall is already half of PX4's 1 s offboard-loss timeout)
    sys.setswitchinterval(0.001)
    say = lambda text: print(text, file=out, flush=True)  # noqa: E731
    plan = plan_flight(args)
    key = signing_key(args)
    req = policy_request(args)
    policy_name, policy_label = req.name, req.label
    say(f"map {plan.map_name}; instruction: {plan.instruction!r}")
    say("landmarks: " + "; ".join(f"{lm.name} (id {lm.object_id}, {lm.how})" for lm in plan.landmarks))
    say(f"policy: {policy_label}")
    from hett_uav.onboard.simproc import FLY_BOOT_HOLD_WALL_S, SimLaunch, SimProcess, SimProcessError

    # the simulator fly starts, as one launch description; its speedup reaches the link from the vehicle
    use_lockstep = args.lockstep if args.lockstep is not None else not args.connect
    launch = None if args.connect else dataclasses.replace(
        SimLaunch.from_fly_args(args), data_root=plan.root, map_name=plan.map_name, start=plan.start,
        lockstep=use_lockstep, hold_at_boot=use_lockstep, boot_hold_wall_s=FLY_BOOT_HOLD_WALL_S)
    speedup = launch.speedup if launch is not None else (args.speedup or 1.0)
    # lockstep or unpaced: the agent reads sim time off the vehicle's own clock (link.py)
    vehicle_clock = use_lockstep or math.isinf(speedup)
    logs = open_flight_logs(args, math.inf if vehicle_clock else speedup)
    logs.decisions.record("event", text="plan", map=plan.map_name, instruction=plan.instruction,
                          policy=policy_label, landmarks=[lm.name for lm in plan.landmarks])
    from hett_uav.onboard.camera import CameraClient
    from hett_uav.onboard.link import MavlinkVehicle
    from hett_uav.onboard.lockstep import LockstepClient
    from hett_uav.onboard.status import StatusPrinter
    from hett_uav.onboard.supervise import Abort, Supervisor

    sim = vehicle = camera = agent = lockstep = None
    supervisor = Supervisor().__enter__()  # threads, the simulator, SIGINT/SIGTERM (supervise.py)
    try:
        if args.connect:
            policy = load_requested_policy(req)
            # the speedup of a vehicle that does not announce one (SIM_SPEEDUP): --speedup, else 1
            vehicle = MavlinkVehicle(args.connect, speedup=speedup, signing_key=key, on_message=logs.tlog.on_message,
                                     vehicle_clock=vehicle_clock)
            camera_at = parse_camera_url(args.camera)
            where = args.connect
        else:
            vehicle = MavlinkVehicle("udpin:127.0.0.1:0", signing_key=key, on_message=logs.tlog.on_message,
                                     vehicle_clock=vehicle_clock)
            say("starting the simulator" + (f" (ground stations: udp 127.0.0.1:{args.gcs_port})"
                                            if args.gcs_port else " (no ground-station port; --gcs-port to add one)"))
            # the simulator loads its map while this process imports torch and loads the checkpoint
            sim = SimProcess(dataclasses.replace(launch, api_port=vehicle.local_port), log_path=logs.dir / "sim.log",
                             wait=False)
            policy = load_requested_policy(req)
            sim.wait_ready()
            for line in sim.lines:
                if not line.startswith("to fly it:"):  # the paste line is for a standalone sim
                    say(f"sim: {line}")
            supervisor.watch_process("simulator", sim.proc)
            if sim.camera is None:
                raise HettError("the simulator printed no camera endpoint")
            camera_at = sim.camera
            where = f"udpin:127.0.0.1:{vehicle.local_port} (the simulator fly started)"
        camera = CameraClient(*camera_at)
        if use_lockstep:
            lockstep = LockstepClient(*camera_at)
        geo = MapGeo(plan.anchor)
        limits = SafetyLimits.for_map(plan.bounds, plan.ground_level_m)
        cfg = AgentConfig(on_arrival=args.on_arrival, allow_real_vehicle=args.allow_real_vehicle,
                          setpoint_rate_hz=args.setpoint_rate, setpoint_frame=args.setpoint_frame,
                          policy_name=policy_name, on_link_loss=args.on_link_loss,
                          require_announced_speedup=launch is not None,
                          stale_give_up_s=args.link_loss_s, ready_timeout_wall_s=args.connect_timeout_s,
                          require_landmarks=True)
        agent = Agent(vehicle, camera, policy, geo, limits, plan.ground_level_m, logs, cfg, print_fn=say,
                      lockstep=lockstep, supervisor=supervisor)
        nav_frame = NavFrame(plan.bounds.x_min, plan.bounds.y_max, plan.ground_level_m)
        say(f"waiting for heartbeat on {where} (up to {cfg.ready_timeout_wall_s:g} s)")
        with StatusPrinter(agent, out=sys.stderr):
            result = agent.fly(plan.instruction, plan.polygons, nav_frame)
    except HettError as exc:
        if agent is None or not agent.armed_once:
            # nothing flew: no half-written log folder. A simulator that refused its input said why in
            # the relayed line; one that crashed keeps its sim.log for the diagnosis.
            if isinstance(exc, SimProcessError) and exc.returncode != EXIT_REFUSED:
                logs.discard()
                say(f"simulator log: {logs.dir / 'sim.log'}")
            else:
                logs.discard(also=("sim.log",))
        raise
    except Abort as abort:  # before the flight began (mid-flight, Agent.fly returns it as the outcome)
        say(f"{abort.outcome}: {abort.detail}; nothing armed")
        if agent is None or not agent.armed_once:
            logs.discard(also=("sim.log",))
        return exit_code(abort.outcome)
    finally:
        supervisor.unwatch_process("simulator")
        with supervisor.deferred():
            for thing in (lockstep, camera, vehicle):
                if thing is not None:
                    thing.close()
            if sim is not None:
                sim.close()
            logs.close()
        supervisor.__exit__(None, None, None)
    summary = summarise(plan, result, policy_label, logs, vehicle.speedup, lockstep is not None)
    logs.write_summary(summary)
    if not args.no_png:
        from hett_uav.citynav.decoded import cache_folder
        from hett_uav.citynav.layout import DataRoot

        rgb = DataRoot(plan.root).rgb_path(plan.map_name)
        try:  # post-flight report: the flight is over, reading the orthophoto is allowed now
            draw_flight_png(logs.png_path, rgb, plan.bounds, result.track_xy, result.decisions, result.start_xy_map,
                            plan.target_xy, title=f"{policy_name}: {plan.instruction}",
                            landmarks=[(lm.name, list(lm.contour_xy)) for lm in plan.landmarks],
                            caption=png_caption(summary), cache=cache_folder(plan.root, plan.map_name))
        except OSError as exc:
            say(f"no flight.png: {exc}")
    say(summary_line(summary))
    say(f"logs: {logs.tlog_path}, {logs.decisions_path}, {logs.summary_path}"
        + ("" if args.no_png else f", {logs.png_path}"))
    if args.json:
        print(json.dumps(summary), file=sys.stdout, flush=True)
    return summary["exit_code"]
