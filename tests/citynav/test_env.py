"""CityNavEnv: seeding determinism, terminated vs truncated, continuous moves, observations."""

import math

import numpy as np
import pytest

from hett_uav.citynav.dataset import CityNavDataset
from hett_uav.citynav.env import CityNavEnv
from hett_uav.citynav.episodes import episode_actions
from hett_uav.citynav.teacher import Action
from hett_uav.errors import HettError

from .conftest import GROUND, MAP_A


@pytest.fixture(scope="module")
def ds(tiny_root):
    return CityNavDataset(tiny_root, refined=True)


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
    assert obs["pose"].tolist() == pytest.approx([1005.0, 2075.0, GROUND + 50.0, 0.0])  # fixed altitude
    assert obs["depth_m"].max() == pytest.approx(50.0, abs=0.01)
    assert "Merton Hall" in obs["instruction"]
    assert len(obs["landmarks"]) == 2 and obs["landmarks"][0].shape[1] == 2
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
    assert r == pytest.approx(info0["distance_to_target_m"] - info["distance_to_target_m"])  # metres gained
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
    obs, r, term, trunc, info = env.fly_towards(x0 + 30.0, y0 - 40.0, max_m=22.0)  # 50 m away, capped at 22 m
    assert not term and not trunc
    x, y, z, yaw = obs["pose"]
    assert math.hypot(x - x0, y - y0) == pytest.approx(22.0)
    assert yaw == pytest.approx(math.atan2(-40.0, 30.0)) and z == z0
    assert info["steps"] == 5 and len(info["trajectory"]) == 6  # 5 + 5 + 5 + 5 + 2
    steps = [math.dist(a[:2], b[:2]) for a, b in zip(info["trajectory"], info["trajectory"][1:])]
    assert steps == pytest.approx([5, 5, 5, 5, 2])
    obs, *_ , info = env.fly_towards(x0 + 30.0, y0 - 40.0, max_m=50.0)
    assert obs["pose"][:2] == pytest.approx((x0 + 30.0, y0 - 40.0))
    obs, *_, info = env.rotate(-math.pi / 2)
    assert obs["pose"][3] == pytest.approx(math.atan2(-40.0, 30.0) - math.pi / 2)
    obs, *_, info = env.forward(12.0)
    assert info["steps"] == 5 + 6 + 1 + 3


def test_teacher_actions_reach_the_goal_in_the_env(ds):
    env = CityNavEnv(ds, "train_seen", render=False, nav_map=False)
    obs, info = env.reset(options={"episode_index": 0})
    ep = env.episode
    for a in episode_actions(ep, ds.ground_level(ep.map_name)):
        obs, r, term, trunc, info = env.step(a)
    assert term and not trunc
    assert info["distance_to_target_m"] < 20.0  # the demonstration's teacher path succeeds


def test_far_markers_are_left_out(ds):
    eps = list(ds.episodes("train_seen"))
    far = type(eps[0])(**{**{k: getattr(eps[0], k) for k in eps[0].__dataclass_fields__}, "dist_marker_to_target": 31.0})
    env = CityNavEnv(ds, "train_seen", episodes=eps + [far])
    assert len(env.episodes) == len(eps)
    assert len(CityNavEnv(ds, "train_seen", episodes=eps + [far], filter_episodes=False).episodes) == len(eps) + 1
