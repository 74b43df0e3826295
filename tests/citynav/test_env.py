"""CityNavEnv: a Gymnasium env (check_env), seeding, terminated vs truncated, continuous moves,
observations; fly_batch drives the same flight logic."""

import dataclasses
import math
from itertools import pairwise

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from hett_uav.citynav.env import CityNavEnv, Flight, fly_batch, straight_poses
from hett_uav.citynav.episodes import episode_actions
from hett_uav.citynav.tasks import Benchmark, Step
from hett_uav.citynav.teacher import Action
from hett_uav.errors import HettError

from .conftest import GROUND, MAP_A


@pytest.fixture(scope="module")
def ds(tiny_root):
    return Benchmark(tiny_root, refined=True)


def test_passes_gymnasium_check_env(ds):
    for kwargs in ({}, {"render": False, "nav_map": False}):
        env = CityNavEnv(ds, "train_seen", **kwargs)
        check_env(env, skip_render_check=True)
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs) and env.action_space.n == 6
        assert set(obs) == ({"pose", "rgb", "depth_m", "nav_map"} if not kwargs else {"pose"})


def test_straight_poses_log_every_5_m():
    poses = straight_poses((0.0, 0.0, 60.0, 0.0), (12.0, 0.0, 60.0, 0.0))
    assert [p[0] for p in poses] == pytest.approx([5.0, 10.0, 12.0])
    assert straight_poses((0.0, 0.0, 60.0, 0.0), (0.0, 0.0, 60.0, 1.0)) == [(0.0, 0.0, 60.0, 1.0)]


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [(info["episode_id"], obs["pose"].tolist(), obs["rgb"].sum())]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append((obs["pose"].tolist(), r, term, trunc, float(obs["depth_m"].sum())))
        if term or trunc:
            break
    return out, info


def test_same_seed_same_rollout(ds):
    rng = np.random.default_rng(7)
    actions = rng.integers(1, 6, size=25).tolist()
    a, _ = _rollout(CityNavEnv(ds, "train_seen"), 3, actions)
    b, _ = _rollout(CityNavEnv(ds, "train_seen"), 3, actions)
    assert a == b
    env = CityNavEnv(ds, "train_seen")
    picks = {env.reset(seed=s)[1]["episode_id"] for s in range(20)}
    assert len(picks) > 1  # the seed does choose among episodes
    first = [env.reset(seed=11)[1]["episode_id"]] + [env.reset()[1]["episode_id"] for _ in range(4)]
    again = [env.reset(seed=11)[1]["episode_id"]] + [env.reset()[1]["episode_id"] for _ in range(4)]
    assert first == again


def test_observation_and_start(ds):
    env = CityNavEnv(ds, "train_seen")
    obs, info = env.reset(options={"episode_index": 1})
    assert obs["rgb"].shape == (224, 224, 3) and obs["depth_m"].shape == (256, 256)
    assert obs["pose"].tolist() == pytest.approx(
        [1005.0, 2075.0, GROUND + 50.0, 0.0]
    )  # fixed altitude
    assert obs["depth_m"].max() == pytest.approx(50.0, abs=0.01)
    assert "Merton Hall" in info["instruction"] and info["task"].instruction == info["instruction"]
    assert len(info["landmarks"]) == 2 and len(info["landmarks"][0][0]) == 2
    assert obs["nav_map"].shape == (3, 240, 240)
    view, explored, landmark = obs["nav_map"]
    assert view.sum() > 0 and np.array_equal(view, explored) and landmark.sum() > 0
    assert info["map_name"] == MAP_A and info["trajectory"] == [tuple(obs["pose"])]
    with pytest.raises(HettError, match="episode_index 9"):
        env.reset(options={"episode_index": 9})


def test_terminated_vs_truncated(ds):
    env = CityNavEnv(ds, "train_seen", max_steps=4)
    _, info0 = env.reset(seed=0)
    obs, r, term, trunc, info = env.step(Action.FORWARD)
    assert r == pytest.approx(
        info0["distance_to_target_m"] - info["distance_to_target_m"]
    )  # metres gained
    assert not term and not trunc
    obs, r, term, trunc, info = env.step(Action.STOP)
    assert term and not trunc and info["steps"] == 2
    with pytest.raises(HettError, match="ended"):
        env.step(Action.FORWARD)
    env.reset(seed=0)
    results = [env.step(Action.TURN_LEFT) for _ in range(4)]
    assert [r[3] for r in results] == [False, False, False, True]
    assert not any(r[2] for r in results)
    assert len(results[-1][4]["trajectory"]) == 5
    # leaving the map truncates: start at the NW corner, face north-west, fly out
    env = CityNavEnv(ds, "train_seen", max_steps=100)
    env.reset(options={"episode_index": 0})
    env.rotate(math.radians(135))
    for _ in range(3):
        obs, r, term, trunc, info = env.forward(5.0)
        if trunc:
            break
    assert trunc and not term and info["left_map"]
    with pytest.raises(HettError, match="reset"):
        CityNavEnv(ds, "train_seen").step(1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown action 7"):
        env.step(7)


def test_continuous_moves_log_every_five_metres(ds):
    env = CityNavEnv(ds, "train_seen", render=False)
    obs, _ = env.reset(options={"episode_index": 0})
    assert "rgb" not in obs
    x0, y0, z0, _ = obs["pose"]
    obs, r, term, trunc, info = env.fly_towards(
        x0 + 30.0, y0 - 40.0, max_m=22.0
    )  # 50 m away, capped at 22 m
    assert not term and not trunc
    x, y, z, yaw = obs["pose"]
    assert math.hypot(x - x0, y - y0) == pytest.approx(22.0)
    assert yaw == pytest.approx(math.atan2(-40.0, 30.0)) and z == z0
    assert info["steps"] == 5 and len(info["trajectory"]) == 6  # 5 + 5 + 5 + 5 + 2
    steps = [math.dist(a[:2], b[:2]) for a, b in pairwise(info["trajectory"])]
    assert steps == pytest.approx([5, 5, 5, 5, 2])
    obs, *_, info = env.fly_towards(x0 + 30.0, y0 - 40.0, max_m=50.0)
    assert obs["pose"][:2] == pytest.approx((x0 + 30.0, y0 - 40.0))
    obs, *_, info = env.rotate(-math.pi / 2)
    assert obs["pose"][3] == pytest.approx(math.atan2(-40.0, 30.0) - math.pi / 2)
    obs, *_, info = env.forward(12.0)
    assert info["steps"] == 5 + 6 + 1 + 3


def test_teacher_actions_reach_the_goal_in_the_env(ds):
    env = CityNavEnv(ds, "train_seen", render=False, nav_map=False)
    obs, info = env.reset(options={"episode_index": 0})
    for a in episode_actions(env.task.episode, env.task.ground_level_m):
        obs, r, term, trunc, info = env.step(a)
    assert term and not trunc
    assert info["distance_to_target_m"] < 20.0  # the demonstration's teacher path succeeds


def test_far_markers_are_left_out(ds):
    tasks = list(ds.tasks("train_seen"))
    far = dataclasses.replace(
        tasks[0], episode=dataclasses.replace(tasks[0].episode, dist_marker_to_target=31.0)
    )
    env = CityNavEnv(ds, "train_seen", tasks=tasks + [far])
    assert len(env.tasks) == len(tasks)
    assert (
        len(CityNavEnv(ds, "train_seen", tasks=tasks + [far], filter_episodes=False).tasks)
        == len(tasks) + 1
    )


class _Scripted:
    """A NavAgent replaying fixed moves (the last one a stop), to compare fly_batch with the env."""

    name, needs_observation = "scripted", False

    def __init__(self, moves, max_calls=10):
        self.moves, self.max_calls = moves, max_calls

    def reset(self, tasks):
        self.k = [0] * len(tasks)

    def act(self, observations, poses):
        out = []
        for i, pose in enumerate(poses):
            dx, dyaw = self.moves[min(self.k[i], len(self.moves) - 1)]
            self.k[i] += 1
            x, y, z, yaw = pose
            out.append(
                Step(tuple(pose), True, {"reason": "done"})
                if dx is None
                else Step(
                    (x + dx * math.cos(yaw + dyaw), y + dx * math.sin(yaw + dyaw), z, yaw + dyaw),
                    False,
                    {"k": self.k[i]},
                )
            )
        return out


def test_fly_batch_flies_what_the_env_flies(ds):
    """fly_batch logs the poses a CityNavEnv logs for the same moves, one by one."""
    tasks = ds.tasks("train_seen")[:2]
    moves = [(12.0, 0.3), (0.0, -1.0), (23.0, 0.0), (None, 0.0)]
    flights = fly_batch(_Scripted(moves), ds, tasks)
    assert len(flights) == 2 and all(f.end_reason == "done" and f.terminated for f in flights)
    for i, f in enumerate(flights):
        env = CityNavEnv(
            ds, "train_seen", tasks=tasks, render=False, nav_map=False, filter_episodes=False
        )
        obs, info = env.reset(options={"episode_index": i})
        for dx, dyaw in moves[:-1]:
            x, y, z, yaw = obs["pose"]
            obs, _, term, trunc, info = env.move_to(
                (x + dx * math.cos(yaw + dyaw), y + dx * math.sin(yaw + dyaw), z, yaw + dyaw)
            )
            assert not term and not trunc
        np.testing.assert_allclose(f.trajectory, info["trajectory"], atol=1e-9)
        assert f.decision_at == [0, 3, 4, 9] and [d.get("k") for d in f.decisions] == [
            1,
            2,
            3,
            None,
        ]
        assert env.stop()[2]
    capped = fly_batch(_Scripted(moves[:1], max_calls=3), ds, tasks[:1])[0]
    assert capped.end_reason == "max_calls" and len(capped.decisions) == 3 and capped.steps == 9
    limited = fly_batch(_Scripted(moves[:1], max_calls=3), ds, tasks[:1], max_steps=4)[0]
    assert limited.truncated and limited.end_reason == "max_steps" and limited.steps == 4
    flight = Flight(tasks[0], max_steps=None, bounds=(0.0, 0.0, 1.0, 1.0))
    flight.move_to(tasks[0].start)
    assert flight.truncated and flight.left_map and flight.end_reason == "left_map"
