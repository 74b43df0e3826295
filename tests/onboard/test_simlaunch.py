"""SimLaunch: the one description of the simulator fly starts, carried from missions to fly and to `sim`."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pytest

from hett_uav.onboard import cli_fly
from hett_uav.onboard.simproc import DEFAULT_SPEEDUP, SimLaunch, SimProcessError


def _fly_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli_fly.add_arguments(parser)
    return parser.parse_args(argv + ["--instruction", "x"])


def test_fly_args_round_trip():
    launch = SimLaunch(data_root=Path("/data/city"), map_name="tinytown_block_1", start=(1.0, 2.5, -0.5),
                       speedup=7.5, seed=3, gcs_port=14551)
    assert SimLaunch.from_fly_args(_fly_args(launch.fly_args())) == launch
    bare = SimLaunch()
    assert bare.fly_args() == ["--speedup", repr(DEFAULT_SPEEDUP), "--seed", "0", "--gcs-port", "0"]
    assert SimLaunch.from_fly_args(_fly_args([])) == bare  # fly's defaults are the launch's defaults
    free = SimLaunch(speedup=math.inf, lockstep=False)
    assert free.fly_args()[-1] == "--no-lockstep" and SimLaunch.from_fly_args(_fly_args(free.fly_args())) == free


def test_sim_argv_matches_the_sim_command():
    from sim_bridge import cli as sim_cli

    launch = SimLaunch(data_root=Path("/d"), map_name="m", start=(5.0, 6.0), speedup=2.0, api_port=40001,
                       gcs_port=40002, params=(("SIM_WIND_SPD", 3.0),))
    parser = argparse.ArgumentParser()
    sim_cli.add_arguments(parser)
    args = parser.parse_args(launch.sim_argv())
    assert (args.data, args.map, args.start, args.speedup) == ("/d", "m", "5.0,6.0", 2.0)
    assert (args.api_port, args.gcs_port, args.camera_port, args.lockstep) == (40001, 40002, 0, True)
    assert args.param == [("SIM_WIND_SPD", 3.0)]
    unpaced = parser.parse_args(SimLaunch(data_root=Path("/d"), map_name="m", speedup=math.inf,
                                          lockstep=False).sim_argv())
    assert math.isinf(unpaced.speedup) and not unpaced.lockstep
    with pytest.raises(SimProcessError, match="data root and a map"):
        SimLaunch(map_name="m").sim_argv()
    held = parser.parse_args(SimLaunch(data_root=Path("/d"), map_name="m", hold_at_boot=True,
                                       boot_hold_wall_s=600.0).sim_argv())
    assert held.lockstep_hold_at_boot and held.lockstep_boot_timeout == 600.0
    unheld = SimLaunch(data_root=Path("/d"), map_name="m", boot_hold_wall_s=600.0)
    assert "--lockstep-boot-timeout" not in unheld.sim_argv()


def test_a_simulator_started_without_waiting_is_ready_after_wait_ready(tiny_root, tmp_path):
    """`SimProcess(..., wait=False)` returns with the simulator loading (fly loads its policy meanwhile);
    `wait_ready` then gives its endpoints, or the simulator's own exit code and error when it refused."""
    from hett_uav.onboard.simproc import SimProcess

    launch = SimLaunch(data_root=Path(tiny_root), map_name="tinytown_block_1", speedup=math.inf)
    with SimProcess(launch, log_path=tmp_path / "sim.log", wait=False) as sim:
        sim.wait_ready()
        assert sim.camera is not None and any(line.startswith("sim ready") for line in sim.lines)
    assert sim.proc.poll() is not None
    bad = SimProcess(SimLaunch(data_root=Path(tiny_root), map_name="nowhere_block_9"), log_path=tmp_path / "bad.log",
                     wait=False)
    with pytest.raises(SimProcessError, match="exited with code 2 before it was ready.*nowhere_block_9") as exc:
        bad.wait_ready()
    assert exc.value.returncode == 2 and bad.proc.poll() == 2
