"""`hett-uav fly` refusals: each a one-line error, exit 2, and nothing started (no simulator, no link)."""

import pytest
from tinycity import make_tiny_city

from hett_uav.cli import main


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return str(make_tiny_city(tmp_path_factory.mktemp("tiny")))


@pytest.mark.parametrize("extra, message", [
    (["--instruction", "go to the Eiffel Tower"], "nearest known landmarks"),
    (["--instruction", "Merton Hall", "--map", "nowhere_block_3"], "nowhere_block_3"),
    (["--instruction", "Merton Hall", "--start", "5,5,0"], "outside"),
    (["--instruction", "Merton Hall", "--connect", "udpin:127.0.0.1:0"], "--camera"),
    (["--instruction", "Merton Hall", "--checkpoint", "/nonexistent/ck.safetensors"], "does not exist"),
    (["--episode", "val_seen:0"], "val_seen"),
])
def test_refusals(root, tmp_path, capsys, extra, message):
    code = main(["fly", "--data", root, "--log-dir", str(tmp_path / "logs"), *extra])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.startswith("hett-uav fly: error:")
    assert not (tmp_path / "logs" / "flight.tlog").exists()


def test_bad_start_syntax(root, capsys):
    with pytest.raises(SystemExit) as info:
        main(["fly", "--data", root, "--instruction", "Merton Hall", "--start", "1"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "x,y[,yaw_rad]" in err
    assert len(err.strip().splitlines()) == 1 and "usage:" not in err  # one line, no usage dump


def test_start_without_yaw_faces_east():
    from hett_uav.onboard.cli_fly import _start

    assert _start("1120,2130") == (1120.0, 2130.0, 0.0)
    assert _start("1120,2130,1.5") == (1120.0, 2130.0, 1.5)


def test_episode_with_instruction_is_refused(root, tmp_path, capsys):
    code = main(["fly", "--data", root, "--episode", "val_seen:0", "--instruction", "Merton Hall",
                 "--log-dir", str(tmp_path / "logs")])
    assert code == 2 and "conflict" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()


def _result(**kw):
    from hett_uav.onboard.agent import FlightResult

    base = dict(outcome="step_limit", steps=21, final_xy_map=(1100.0, 2100.0, 62.0), path_length_m=80.0,
                sim_time_s=40.0, wall_time_s=8.0, track_xy=[(1120.0, 2120.0), (1100.0, 2100.0)],
                goal_xy_map=(1175.0, 2175.0), goal_distance_m=106.07)
    return FlightResult(**{**base, **kw})


def _plan(target_xy=None):
    from hett_uav.onboard.cli_fly import FlightPlan

    return FlightPlan("/r", "tinytown_block_1", "Merton Hall", [], [], None, 12.0, None, None, target_xy,
                      "val_seen:0 ep" if target_xy else None)


def test_summary_says_why_the_flight_ended_and_how_far_from_the_goal():
    """A step-limit flight is never summarised as 'arrived'; the exit code is the outcomes table's."""
    from hett_uav.errors import EXIT_INCOMPLETE
    from hett_uav.onboard.cli_fly import summarise, summary_line

    s = summarise(_plan(target_xy=(1175.0, 2175.0)), _result(), "scripted", None, 5.0)
    assert s["outcome"] == "step_limit" and s["exit_code"] == EXIT_INCOMPLETE
    assert "decision limit" in s["end_reason"] and s["goal_distance_m"] == pytest.approx(106.07)
    line = summary_line(s)
    assert line.startswith("summary: step_limit (the decision limit ran out") and "arrived" not in line
    assert "106.1 m from the agent's goal" in line and "from the episode's target: not a success" in line
    assert line.endswith(f"exit {EXIT_INCOMPLETE}")


@pytest.mark.parametrize("outcome, code", [("arrived", 0), ("operator_takeover", 4), ("camera_lost", 5),
                                           ("telemetry_lost", 5)])
def test_summary_exit_code_follows_the_outcome_table(outcome, code):
    from hett_uav.onboard.cli_fly import summarise, summary_line

    s = summarise(_plan(), _result(outcome=outcome), "scripted", None, 5.0)
    assert s["exit_code"] == code and summary_line(s).startswith(f"summary: {outcome} (")


def test_connect_to_nothing_says_what_it_waits_for_and_leaves_no_log_folder(root, tmp_path, capsys):
    from hett_uav.onboard.simproc import free_udp_port

    logs = tmp_path / "logs"
    code = main(["fly", "--data", root, "--instruction", "Merton Hall", "--policy", "scripted",
                 "--connect", f"udpin:127.0.0.1:{free_udp_port()}", "--camera", "tcp://127.0.0.1:9",
                 "--connect-timeout-s", "0.5", "--log-dir", str(logs)])
    out = capsys.readouterr()
    assert code == 2 and "waiting for heartbeat on udpin:127.0.0.1:" in out.out
    assert "heartbeat" in out.err and not logs.exists()


def test_fly_starts_its_simulator_without_a_ground_station_port():
    """Two vehicles on one ground station: fly's own sim must not send to 14550 unless asked."""
    from hett_uav.cli import build_parser

    args = build_parser("fly").parse_args(["fly", "--instruction", "x"])
    assert args.gcs_port == 0


def _children_running_the_simulator() -> list[int]:
    import os
    from pathlib import Path

    pids = []
    for proc in Path("/proc").iterdir():
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and b"sim" in cmd and any(b"hett_uav.cli" in c for c in cmd):
            pids.append(int(proc.name))
    return pids


def test_the_simulator_starts_before_the_policy_loads_and_a_bad_checkpoint_stops_it(root, tmp_path, capsys):
    """fly starts its simulator, then loads HETT while the simulator loads its map. A checkpoint that
    fails to load (here: tensors that do not match the sidecar's digest) is still a refusal (exit 2, one
    line), the simulator is stopped and no log folder is left; a missing checkpoint is refused before the
    simulator starts."""
    import shutil

    from hett_uav.policy.shipped import default_checkpoint_path, sidecar_path

    shipped = default_checkpoint_path()
    if shipped is None:
        pytest.skip("no shipped checkpoint")
    bad = tmp_path / "bad.safetensors"
    shutil.copy(sidecar_path(shipped), sidecar_path(bad))
    bad.write_bytes(b"\0" * 64)
    code = main(["fly", "--data", root, "--instruction", "Merton Hall", "--checkpoint", str(bad), "--speedup", "max",
                 "--log-dir", str(tmp_path / "logs")])
    out, err = capsys.readouterr()
    assert code == 2 and err.startswith("hett-uav fly: error:") and "sha256 differs" in err
    assert "starting the simulator" in out  # started before the checkpoint was read
    assert not (tmp_path / "logs").exists()
    assert _children_running_the_simulator() == []
    code = main(["fly", "--data", root, "--instruction", "Merton Hall",
                 "--checkpoint", str(tmp_path / "none.safetensors"), "--log-dir", str(tmp_path / "logs")])
    out, err = capsys.readouterr()
    assert code == 2 and "does not exist" in err and "starting the simulator" not in out


def test_flying_an_episode_reads_objects_json_once(tmp_path, monkeypatch):
    """`fly --episode`: the episode's dataset reads objects.json for its landmark phrases, and the flight's
    landmarks come from that same read, not from a second one."""
    from pathlib import Path

    from tinycity import MAP

    from hett_uav.citynav import formats
    from hett_uav.citynav.formats import Description, Episode, save_descriptions, save_episodes
    from hett_uav.citynav.layout import DataRoot
    from hett_uav.cli import build_parser
    from hett_uav.onboard.cli_fly import plan_flight

    root = DataRoot(make_tiny_city(tmp_path / "city"))
    ep = Episode("tinytown", 1, [9], [0], ["the car south west of Merton Hall"], [[1120.0, 2120.0, 62.0, 0.0, 0.0]],
                 [[1100.0, 2100.0, 14.0]], [[1100.0, 2100.0, 12.0]], 1.0, 0.0, "val_seen")
    save_episodes(root.episodes_path("val_seen", refined=True), [ep])
    save_descriptions(root.descriptions_path, {MAP: {9: [Description("car", ["merton hall"], [])]}})
    opened = []

    def counting_open(path, *args, **kwargs):
        if Path(path) == root.objects_path:
            opened.append(path)
        return open(path, *args, **kwargs)

    monkeypatch.setattr(formats, "open", counting_open, raising=False)
    plan = plan_flight(build_parser("fly").parse_args(["fly", "--data", str(root.path), "--episode", "val_seen:0"]))
    assert plan.episode_label.startswith("val_seen:0")
    assert [lm.name for lm in plan.landmarks] == ["Merton Hall"]
    assert len(opened) == 1
