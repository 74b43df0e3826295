"""Scripted missions: one YAML file per mission, flown closed loop and checked against its expectations.

    name: merton-hall-typo            # optional, default: the file name
    map: tinytown_block_1             # optional, default: the data root's default map
    start: [1120, 2120, 0.0]          # optional x, y, yaw_rad in xy_map (default: the map centre)
    instruction: "fly to the merton hal"
    episode: val_seen:0               # instead of map/start/instruction: a dataset episode (or "demo");
                                      # reach_within_m then scores against the episode's target
    policy: hett                      # hett (default) or scripted (NOT HETT: tests the loop only)
    speedup: max                      # sim seconds per wall second, or max (default): the agent holds
                                      # the vehicle's clock while it decides (lockstep), so the flight
                                      # is the same at any speedup
    on_arrival: hold                  # hold or land
    setpoint_frame: local_ned         # local_ned (default) or global_int
    timeout_s: 240                    # wall seconds before the mission is failed and everything killed
    expect:
      reach_within_m: 20              # the final position within this of the target (2-D)
      target_xy: [1175, 2175]         # ... the target, or
      target_landmark: Merton Hall    # ... a landmark whose footprint centroid is the target
      refuse_to_start: true           # the agent must exit non-zero and the vehicle never arm
      operator_takeover_at_step: 2    # the runner, as operator, switches to Hold at that decision;
                                      # the agent must report the takeover and stop commanding
      watched_by_mavproxy: true       # a MAVProxy on the GCS port must see the agent's STATUSTEXT

`{landmark:N}` in `instruction` or `expect.target_landmark` stands for the N-th named landmark of the map
(by object id, duplicates merged), so built-in missions survive a regenerated city with other names.

A wrong field is a MissionError naming the file and the field. The runner (`run_mission`) starts the agent
(`hett-uav fly`) as a child process, which starts the vehicle as its own child: three processes, loopback
ports chosen by the OS, all of them stopped at the end.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hett_uav import px4
from hett_uav.errors import EXIT_REFUSED, FormatError
from hett_uav.io import write_bytes
from hett_uav.onboard.outcomes import OUTCOMES
from hett_uav.onboard.simproc import SimLaunch, stop_process_group

_PLACEHOLDER = re.compile(r"\{landmark:(\d+)\}")

TOP_FIELDS = {"name", "map", "start", "instruction", "episode", "policy", "speedup", "on_arrival", "timeout_s",
              "expect", "description", "checkpoint", "setpoint_frame"}
EXPECT_FIELDS = {"reach_within_m", "target_xy", "target_landmark", "refuse_to_start", "operator_takeover_at_step",
                 "watched_by_mavproxy", "outcome"}


class MissionError(FormatError):
    """A mission file that does not follow the schema: names the file and the field."""

    def __init__(self, path, field: str | None, problem: str):
        super().__init__(path, None, field, problem)


@dataclass
class Expect:
    reach_within_m: float | None = None
    target_xy: tuple[float, float] | None = None
    target_landmark: str | None = None
    refuse_to_start: bool = False
    operator_takeover_at_step: int | None = None
    watched_by_mavproxy: bool = False
    outcome: str | None = None


@dataclass
class Mission:
    path: Path
    name: str
    instruction: str | None
    episode: str | None = None
    map: str | None = None
    start: tuple[float, float, float] | None = None
    policy: str = "hett"
    checkpoint: str | None = None
    speedup: float = math.inf
    on_arrival: str = "hold"
    setpoint_frame: str = "local_ned"
    timeout_s: float = 240.0
    description: str = ""
    expect: Expect = field(default_factory=Expect)


#: A number YAML 1.1 (PyYAML) reads as text: an exponent without a sign, as in `1.0e308` or `5e1`.
_YAML12_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE]\d+")
#: sim seconds per wall second a mission may ask for (`max` = as fast as the machine goes)
MAX_SPEEDUP = 1000.0


def _number(path, fld, v, positive=False, integer=False, hi=None):
    if isinstance(v, str) and _YAML12_FLOAT.fullmatch(v.strip()):
        v = float(v)  # a number to a reader; PyYAML's YAML 1.1 wants `1.0e+308`
    if isinstance(v, float) and not math.isfinite(v):
        raise MissionError(path, fld, f"{v!r} is out of range (a finite number)")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MissionError(path, fld, f"expected a number, got {v!r}")
    if hi is not None and v > hi:
        raise MissionError(path, fld, f"{v:g} is out of range (at most {hi:g})")
    if integer and int(v) != v:
        raise MissionError(path, fld, f"expected an integer, got {v!r}")
    if positive and not v > 0:
        raise MissionError(path, fld, f"must be > 0, got {v!r}")
    return int(v) if integer else float(v)


def _vector(path, fld, v, n):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise MissionError(path, fld, f"expected a list of {n} numbers, got {v!r}")
    return tuple(_number(path, f"{fld}[{i}]", x) for i, x in enumerate(v))


def _string(path, fld, v):
    if not isinstance(v, str) or not v.strip():
        raise MissionError(path, fld, f"expected a non-empty string, got {v!r}")
    return v.strip()


def _bool(path, fld, v):
    if not isinstance(v, bool):
        raise MissionError(path, fld, f"expected true or false, got {v!r}")
    return v


def load_mission(path: str | Path) -> Mission:
    """Read and validate one mission file."""
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise MissionError(path, None, f"cannot read: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        what = getattr(exc, "problem", None) or " ".join(str(exc).split())
        raise MissionError(path, None, f"not valid YAML{where}: {what}") from None
    if not isinstance(raw, dict):
        raise MissionError(path, None, "expected a mapping of mission fields")
    unknown = sorted(set(raw) - TOP_FIELDS)
    if unknown:
        raise MissionError(path, unknown[0], f"unknown field; known fields: {', '.join(sorted(TOP_FIELDS))}")
    if "instruction" not in raw and "episode" not in raw:
        raise MissionError(path, "instruction", "missing (give an instruction or an episode)")
    m = Mission(path=path, name=_string(path, "name", raw["name"]) if "name" in raw else path.stem,
                instruction=_string(path, "instruction", raw["instruction"]) if "instruction" in raw else None)
    if "episode" in raw:
        ep = _string(path, "episode", raw["episode"])
        split, sep, n = ep.partition(":")
        if ep != "demo" and not (sep and split and n.isdigit()):
            raise MissionError(path, "episode", f"expected SPLIT:N (e.g. val_seen:0) or demo, got {ep!r}")
        m.episode = ep
    if "map" in raw:
        m.map = _string(path, "map", raw["map"])
    if "start" in raw:
        m.start = _vector(path, "start", raw["start"], 3)
    if "policy" in raw:
        if raw["policy"] not in ("hett", "scripted"):
            raise MissionError(path, "policy", f"expected hett or scripted, got {raw['policy']!r}")
        m.policy = raw["policy"]
    if "checkpoint" in raw:
        m.checkpoint = _string(path, "checkpoint", raw["checkpoint"])
    if "speedup" in raw:
        m.speedup = math.inf if raw["speedup"] == "max" else _number(path, "speedup", raw["speedup"], positive=True,
                                                                                   hi=MAX_SPEEDUP)
    if "on_arrival" in raw:
        if raw["on_arrival"] not in ("hold", "land"):
            raise MissionError(path, "on_arrival", f"expected hold or land, got {raw['on_arrival']!r}")
        m.on_arrival = raw["on_arrival"]
    if "setpoint_frame" in raw:
        if raw["setpoint_frame"] not in ("local_ned", "global_int"):
            raise MissionError(path, "setpoint_frame",
                               f"expected local_ned or global_int, got {raw['setpoint_frame']!r}")
        m.setpoint_frame = raw["setpoint_frame"]
    if "timeout_s" in raw:
        m.timeout_s = _number(path, "timeout_s", raw["timeout_s"], positive=True)
    if "description" in raw:
        m.description = _string(path, "description", raw["description"])
    ex = raw.get("expect", {})
    if not isinstance(ex, dict):
        raise MissionError(path, "expect", "expected a mapping of expectations")
    unknown = sorted(set(ex) - EXPECT_FIELDS)
    if unknown:
        raise MissionError(path, f"expect.{unknown[0]}",
                           f"unknown expectation; known: {', '.join(sorted(EXPECT_FIELDS))}")
    e = m.expect
    if "reach_within_m" in ex:
        e.reach_within_m = _number(path, "expect.reach_within_m", ex["reach_within_m"], positive=True)
    if "target_xy" in ex:
        e.target_xy = _vector(path, "expect.target_xy", ex["target_xy"], 2)
    if "target_landmark" in ex:
        e.target_landmark = _string(path, "expect.target_landmark", ex["target_landmark"])
    if "refuse_to_start" in ex:
        e.refuse_to_start = _bool(path, "expect.refuse_to_start", ex["refuse_to_start"])
    if "operator_takeover_at_step" in ex:
        v = _number(path, "expect.operator_takeover_at_step", ex["operator_takeover_at_step"], integer=True)
        if v < 0:
            raise MissionError(path, "expect.operator_takeover_at_step", f"must be >= 0, got {v}")
        e.operator_takeover_at_step = v
    if "watched_by_mavproxy" in ex:
        e.watched_by_mavproxy = _bool(path, "expect.watched_by_mavproxy", ex["watched_by_mavproxy"])
    if "outcome" in ex:
        if ex["outcome"] not in OUTCOMES:
            raise MissionError(path, "expect.outcome", f"expected one of {', '.join(OUTCOMES)}, got {ex['outcome']!r}")
        e.outcome = ex["outcome"]
    if e.target_xy is not None and e.target_landmark is not None:
        raise MissionError(path, "expect.target_xy", "give expect.target_xy or expect.target_landmark, not both")
    if e.reach_within_m is not None and e.target_xy is None and e.target_landmark is None and m.episode is None:
        raise MissionError(path, "expect.reach_within_m",
                           "needs a target: expect.target_xy, expect.target_landmark, or an episode")
    if (e.target_xy is not None or e.target_landmark is not None) and e.reach_within_m is None:
        raise MissionError(path, "expect.reach_within_m", "a target without reach_within_m checks nothing")
    if e.refuse_to_start and (e.reach_within_m is not None or e.operator_takeover_at_step is not None):
        raise MissionError(path, "expect.refuse_to_start",
                           "a refused mission cannot also reach a target or be taken over")
    return m


def resolve_landmarks(m: Mission, data_root: str | Path) -> Mission:
    """A copy of `m` with every `{landmark:N}` replaced by the N-th named landmark of its map."""
    import dataclasses

    if not any(_PLACEHOLDER.search(t or "") for t in (m.instruction, m.expect.target_landmark)):
        return m
    from hett_uav.citynav import cache
    from hett_uav.citynav.formats import load_map_objects
    from hett_uav.citynav.layout import DataRoot
    from hett_uav.onboard.grounding import landmarks_of

    name = m.map or cache.default_map_name(data_root)
    names = [o.name for o in landmarks_of(load_map_objects(DataRoot(data_root).objects_path, name))]

    def sub(text: str | None, fld: str) -> str | None:
        if text is None:
            return None

        def one(match):
            i = int(match.group(1))
            if i >= len(names):
                raise MissionError(m.path, fld, f"{match.group(0)}: {name} has only {len(names)} named landmarks")
            return names[i]

        return _PLACEHOLDER.sub(one, text)

    expect = dataclasses.replace(m.expect, target_landmark=sub(m.expect.target_landmark, "expect.target_landmark"))
    return dataclasses.replace(m, instruction=sub(m.instruction, "instruction"), expect=expect)


def collect_missions(target: str | Path) -> list[Mission]:
    """One file, or every *.yaml / *.yml in a folder (sorted); every file is validated before any flies."""
    target = Path(target)
    if target.is_dir():
        files = sorted([*target.glob("*.yaml"), *target.glob("*.yml")])
        if not files:
            raise MissionError(target, None, "no *.yaml mission files in this folder")
    elif target.exists():
        files = [target]
    else:
        raise MissionError(target, None, "no such mission file or folder")
    missions = [load_mission(f) for f in files]
    seen: dict[str, Path] = {}
    for m in missions:  # each mission's logs go to WORK_DIR/NAME
        if m.name in seen:
            raise MissionError(m.path, "name", f"{m.name!r} is also the name of {seen[m.name]} "
                                               "(each mission's logs go to a folder of its name)")
        seen[m.name] = m.path
    return missions


# ------------------------------------------------------------------------------------------------
@dataclass
class MissionResult:
    name: str
    passed: bool
    outcome: str
    reasons: list[str]
    steps: int | None = None
    ne_m: float | None = None
    sim_time_s: float | None = None
    wall_time_s: float = 0.0
    speedup: float | str | None = None
    exit_code: int | None = None
    log_dir: str = ""


class GcsObserver:
    """The runner's ground station: listens where telemetry goes, records armed/mode/STATUSTEXT, and can
    send the operator's mode change."""

    def __init__(self, port: int):
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.port = self.conn.port.getsockname()[1]
        self.ever_armed = False
        self.modes: list[int] = []
        self.statustexts: list[tuple[int, int, str]] = []  # (sysid, compid, text)
        self.heartbeats = 0
        self.last_rx = time.monotonic()  # when the last message arrived
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True, name="gcs-observer")
        self._t.start()

    def _run(self) -> None:
        mav = self.mavutil.mavlink
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_hb > 0.2:
                last_hb = now
                try:
                    self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                except OSError:
                    pass
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except OSError:
                continue
            if msg is None:
                continue
            self.last_rx = time.monotonic()
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                if msg.get_srcComponent() == 1:
                    self.heartbeats += 1
                    if msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
                        self.ever_armed = True
                    if not self.modes or self.modes[-1] != msg.custom_mode:
                        self.modes.append(int(msg.custom_mode))
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self.statustexts.append((msg.get_srcSystem(), msg.get_srcComponent(), text.rstrip("\x00")))

    def drain(self, quiet_s: float, most_s: float) -> None:
        """Wait until nothing has arrived for `quiet_s` (what was sent is read), at most `most_s`."""
        end = time.monotonic() + most_s
        while (now := time.monotonic()) < end and now - self.last_rx < quiet_s:
            time.sleep(min(quiet_s, end - now) / 2)

    def set_hold(self) -> None:
        """The operator's takeover: DO_SET_MODE Hold, sent three times (UDP may drop one)."""
        for _ in range(3):
            self.conn.mav.command_long_send(1, 1, px4.MAV_CMD_DO_SET_MODE, 0, *px4.HOLD.do_set_mode_params(),
                                            0, 0, 0, 0)
            time.sleep(0.02)

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=2)
        self.conn.close()


def _free_udp_port() -> int:
    from hett_uav.onboard.simproc import free_udp_port

    return free_udp_port()


def _target_of(m: Mission, data_root: Path, map_name: str | None) -> tuple[float, float] | None:
    e = m.expect
    if e.target_xy is not None:
        return e.target_xy
    if e.target_landmark is None:
        return None
    from hett_uav.citynav import cache
    from hett_uav.citynav.formats import load_map_objects
    from hett_uav.citynav.layout import DataRoot
    from hett_uav.onboard.grounding import landmarks_of, normalise
    from hett_uav.onboard.scripted import polygon_centroid

    name = map_name or cache.default_map_name(data_root)
    objs = load_map_objects(DataRoot(data_root).objects_path, name)
    for obj in landmarks_of(objs):
        if normalise(obj.name) == normalise(e.target_landmark):
            return polygon_centroid(obj.contour)
    raise MissionError(m.path, "expect.target_landmark", f"no landmark named {e.target_landmark!r} on {name}")


def run_mission(m: Mission, data_root: str | Path | None, work_dir: str | Path,
                cancel: threading.Event | None = None) -> MissionResult:
    """Fly one mission closed loop and check its expectations; `cancel` set (the runner interrupted)
    kills its agent and fails it. Missions may run concurrently (distinct names: distinct folders)."""
    from hett_uav.citynav import cache
    from hett_uav.onboard.logs import read_jsonl

    root = cache.ensure_data(data_root)
    m = resolve_landmarks(m, root)
    work = Path(work_dir) / m.name
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    target = _target_of(m, root, m.map)
    gcs = GcsObserver(0)
    mavproxy = None
    obs_port = gcs.port
    wall0 = time.monotonic()
    reasons: list[str] = []
    try:
        if m.expect.watched_by_mavproxy:
            exe = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
            if not Path(exe).exists():
                raise MissionError(m.path, "expect.watched_by_mavproxy", "mavproxy.py is not installed")
            vehicle_gcs_port = _free_udp_port()
            mp_log = open(work / "mavproxy.out", "wb")
            mavproxy = subprocess.Popen(
                [sys.executable, exe, f"--master=udpin:127.0.0.1:{vehicle_gcs_port}", f"--out=udp:127.0.0.1:{obs_port}",
                 "--daemon", "--nowait", "--cmd=set param_ftp false", f"--state-basedir={work}"],
                stdin=subprocess.PIPE, stdout=mp_log, stderr=subprocess.STDOUT, cwd=work, start_new_session=True)
            mp_log.close()
        else:
            vehicle_gcs_port = obs_port
        launch = SimLaunch(data_root=Path(root), map_name=m.map, start=m.start, speedup=m.speedup,
                           gcs_port=vehicle_gcs_port)
        cmd = [sys.executable, "-m", "hett_uav.cli", "fly", *launch.fly_args(), "--json",
               "--log-dir", str(work / "logs"), *_plan_args(m)]
        agent_out = open(work / "agent.out", "wb")
        agent = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=agent_out, start_new_session=True)
        agent_out.close()
        stdout_lines: list[bytes] = []
        reader = threading.Thread(target=lambda: stdout_lines.extend(agent.stdout), daemon=True)
        reader.start()
        took_over_at = None
        decisions_path = work / "logs" / "decisions.jsonl"
        deadline = wall0 + m.timeout_s
        n = m.expect.operator_takeover_at_step
        # the reader ends when the agent closes its stdout (it exits): joining it wakes at once
        while reader.is_alive() and (left := deadline - time.monotonic()) > 0:
            if cancel is not None and cancel.is_set():
                break
            reader.join(min(left, 0.02 if n is not None and took_over_at is None else 0.1))
            if n is not None and took_over_at is None and decisions_path.exists():
                steps = [r for r in read_jsonl(decisions_path) if r.get("kind") == "decision"]
                if len(steps) > n:
                    gcs.set_hold()
                    took_over_at = time.monotonic()
        try:
            if cancel is None or not cancel.is_set():
                agent.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
        if agent.poll() is None:
            if cancel is not None and cancel.is_set():
                reasons.append("cancelled (the runner was interrupted): killed")
            else:
                reasons.append(f"agent still running after {m.timeout_s:g} s: killed")
            stop_process_group(agent)
        reader.join(timeout=5)
        agent.stdout.close()
        # the vehicle stopped with the agent: read what it sent last (the last STATUSTEXT, heartbeats);
        # MAVProxy forwards on its own schedule, so it gets the full 0.3 s
        if mavproxy is not None:
            time.sleep(0.3)
        else:
            gcs.drain(quiet_s=0.05, most_s=0.3)
    finally:
        gcs.close()
        if mavproxy is not None:
            stop_process_group(mavproxy)
    wall = time.monotonic() - wall0
    summary: dict[str, Any] = {}
    for line in reversed(stdout_lines):
        try:
            summary = json.loads(line)
            break
        except ValueError:
            continue
    write_bytes(work / "agent.stdout", b"".join(stdout_lines))
    code = agent.returncode
    outcome = summary.get("outcome", "refused" if code == EXIT_REFUSED else f"exit {code}")
    e = m.expect
    ne = None
    if e.refuse_to_start:
        if code != EXIT_REFUSED:
            reasons.append(f"expected a refusal (exit {EXIT_REFUSED}), got exit {code}")
        if gcs.ever_armed:
            reasons.append("the vehicle armed although the mission had to be refused")
    else:
        if not summary:
            said = agent_error_line(work / "agent.out")
            reasons.append(f"agent printed no JSON summary (exit {code})"
                           + (f": {said}" if said else f"; see {work / 'agent.out'}"))
        want = e.outcome or ("operator_takeover" if e.operator_takeover_at_step is not None else "arrived")
        if summary and outcome != want:
            reasons.append(f"outcome {outcome}, expected {want}")
        if e.operator_takeover_at_step is not None:
            if took_over_at is None:
                reasons.append(f"the flight never reached step {e.operator_takeover_at_step}")
            else:
                late = _setpoints_after_takeover(work / "logs" / "flight.tlog", gcs)
                if late:
                    reasons.append(late)
        if target is not None and summary.get("final_xy_map"):
            fx, fy = summary["final_xy_map"][:2]
            ne = math.hypot(fx - target[0], fy - target[1])
        elif summary.get("ne_m") is not None:
            ne = float(summary["ne_m"])
        if e.reach_within_m is not None:
            if ne is None:
                reasons.append("no final position or target to check reach_within_m against")
            elif ne > e.reach_within_m:
                reasons.append(f"ended {ne:.1f} m from the target (allowed {e.reach_within_m:g} m)")
        if e.watched_by_mavproxy:
            agent_texts = [t for s, c, t in gcs.statustexts if c == 191]
            if not agent_texts:
                reasons.append("MAVProxy on the GCS port forwarded no STATUSTEXT from the agent (component 191)")
            if not gcs.heartbeats:
                reasons.append("MAVProxy on the GCS port forwarded no vehicle heartbeat")
    return MissionResult(m.name, not reasons, outcome, reasons, summary.get("steps"), ne, summary.get("sim_time_s"),
                         wall, summary.get("speedup"), code, str(work))


def agent_error_line(path: Path) -> str | None:
    """The agent's own error line ("hett-uav fly: error: ...") from its stderr log, else its last line."""
    try:
        lines = [ln.strip() for ln in path.read_text(encoding="utf-8", errors="replace").splitlines() if ln.strip()]
    except OSError:
        return None
    errors = [ln for ln in lines if "error:" in ln]
    return (errors[-1] if errors else lines[-1] if lines else None)


def _plan_args(m: Mission) -> list[str]:
    """The `hett-uav fly` options of a mission's agent: policy, instruction or episode, checkpoint."""
    argv = ["--policy", m.policy, "--on-arrival", m.on_arrival, "--setpoint-frame", m.setpoint_frame]
    for option, value in (("--instruction", m.instruction), ("--episode", m.episode),
                          ("--checkpoint", m.checkpoint)):
        if value:
            argv += [option, value]
    return argv


def fly_argv(m: Mission, root: str | Path) -> list[str]:
    """The `hett-uav fly` arguments a mission's flight plan is made of (no ports, logs or speed)."""
    argv = ["fly", "--data", str(root), *_plan_args(m)]
    if m.map:
        argv += ["--map", m.map]
    if m.start:
        argv += ["--start", ",".join(repr(v) for v in m.start)]
    return argv


def check_mission(m: Mission, data_root: str | Path | None) -> list[str]:
    """What would stop `m` on this data root, found without flying: its map, episode, start pose,
    instruction (grounded on the map's landmarks), target landmark and checkpoint. A mission that
    expects a refusal must be refused by the same planning."""
    from hett_uav.citynav import cache
    from hett_uav.cli import build_parser
    from hett_uav.errors import HettError
    from hett_uav.onboard.cli_fly import check_request, plan_flight

    problems: list[str] = []
    root = cache.ensure_data(data_root)
    try:
        m = resolve_landmarks(m, root)
        _target_of(m, root, m.map)
    except HettError as exc:
        return [str(exc)]
    try:
        args = build_parser("fly").parse_args(fly_argv(m, root))
    except SystemExit:
        return ["its flight flags do not parse (see the error above)"]
    try:
        check_request(args)
        plan_flight(args)
    except HettError as exc:
        if not m.expect.refuse_to_start:
            problems.append(f"fly would refuse it: {exc}")
    else:
        if m.expect.refuse_to_start and m.policy == "scripted":
            problems.append("expects a refusal, but its flight plan is accepted on this data")
    if m.checkpoint and not Path(m.checkpoint).exists():
        problems.append(f"checkpoint {m.checkpoint} does not exist")
    return problems


def _setpoints_after_takeover(tlog: Path, gcs: GcsObserver) -> str | None:
    """The agent must stop commanding once the vehicle reports a mode other than Offboard: count the
    setpoints it sent after the first vehicle heartbeat that showed the operator's Hold."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    if not tlog.exists():
        return "no flight.tlog to check the takeover"
    log = mavutil.mavlink_connection(str(tlog))
    offboard_seen = hold_seen = False
    after = 0
    while True:
        msg = log.recv_match()
        if msg is None:
            break
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            if msg.custom_mode == px4.OFFBOARD.custom_mode:
                offboard_seen = True
            elif offboard_seen and msg.custom_mode == px4.HOLD.custom_mode:
                hold_seen = True
        elif kind.startswith("SET_POSITION_TARGET") and hold_seen:
            after += 1
    log.close()
    if not hold_seen:
        return "the vehicle never reported the operator's Hold"
    # setpoints already queued in the streamer when the Hold heartbeat arrived: at most a couple
    return f"the agent sent {after} setpoints after the vehicle reported Hold" if after > 3 else None


def format_table(results: list[MissionResult]) -> str:
    head = ["mission", "result", "outcome", "steps", "NE m", "sim s", "wall s", "x real time"]
    rows = []
    for r in results:
        ratio = (r.sim_time_s / r.wall_time_s) if r.sim_time_s and r.wall_time_s else None
        rows.append([r.name, "PASS" if r.passed else "FAIL", r.outcome, "" if r.steps is None else str(r.steps),
                     "" if r.ne_m is None else f"{r.ne_m:.1f}", "" if r.sim_time_s is None else f"{r.sim_time_s:.1f}",
                     f"{r.wall_time_s:.1f}", "" if ratio is None else f"{ratio:.1f}"])
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    for r in results:
        for why in r.reasons:
            lines.append(f"{r.name}: {why}")
    return "\n".join(lines)
