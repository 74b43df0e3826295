"""The shipped HETT flies CityNav episodes on real PX4 SITL (SIH) with the external camera: PX4 boots at the
episode's start (`hett-uav camera --print-home --episode`), the agent is `hett-uav fly --episode --connect`."""

from __future__ import annotations

import json

import pytest
from flightcheck import fly_cli, read_flight, step_errors_m
from px4sih import SPEED, Rig, needs_px4, print_home

from hett_uav.errors import EXIT_INCOMPLETE, EXIT_OK

pytestmark = [needs_px4, pytest.mark.mavlink, pytest.mark.slow]
pytest.importorskip("torch")

DEMO = "val_seen:2"  # README's demo episode
UNSEEN = ("test_unseen:0", "test_unseen:1")


@pytest.fixture(scope="module")
def data_root():
    from hett_uav.citynav.cache import ensure_data

    return ensure_data(None)


def fly_episode(root, episode: str, tmp_path) -> tuple[dict, list[float]]:
    from hett_uav.citynav.dataset import CityNavDataset

    split, _, n = episode.partition(":")
    map_name = CityNavDataset(root).episodes(split)[int(n)].map_name
    with Rig(tmp_path / "px4", root, map_name, print_home("--data", str(root), "--episode", episode), SPEED) as rig:
        done = fly_cli([*rig.fly_args(root, map_name), "--episode", episode, "--log-dir", str(tmp_path / "logs"),
                        "--no-png", "--json"], timeout_s=600)
    assert done.returncode in (EXIT_OK, EXIT_INCOMPLETE), done.stdout[-3000:] + done.stderr[-2000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    decisions, _ = read_flight(tmp_path / "logs")
    return summary, step_errors_m(decisions)


@pytest.mark.parametrize("episode", (DEMO, *UNSEEN))
def test_episodes_fly_on_px4(data_root, tmp_path, episode):
    """HETT may or may not find the target (on sim_bridge the shipped checkpoint ends the demo episode by
    its stop, 2.8 m from it, after 9 decisions: README "Quickstart"); the flight itself must run to its end
    on PX4, every step tracked within 2 m."""
    s, errors = fly_episode(data_root, episode, tmp_path)
    assert s["policy"].startswith("HETT") and s["vehicle"].startswith("simulator"), s
    assert s["outcome"] in ("arrived", "step_limit") and s["steps"] >= 2, s
    assert errors and max(errors) <= 2.0, errors
