"""Teacher actions, HETT labels and episode generation on hand-made paths."""

import math
from itertools import pairwise

import pytest

from hett_uav.citynav import episodes as E
from hett_uav.citynav.formats import Episode
from hett_uav.citynav.navmap import NavFrame
from hett_uav.citynav.teacher import (
    Action,
    apply_action,
    grid_cell,
    hett_labels,
    progress_label,
    relative_heading_sincos,
    teacher_action,
    teacher_actions,
    teacher_rollout,
)


def _episode(traj, marker, dist_marker=3.0):
    return Episode("birmingham", 1, [7], [0], ["fly to the red car"], traj, [marker], [[marker[0], marker[1], 0.0]],
                   1.0, dist_marker, "train_seen")


def test_action_order_and_moves():
    assert [a.value for a in Action] == [0, 1, 2, 3, 4, 5]
    assert [a.name for a in Action] == ["STOP", "FORWARD", "TURN_RIGHT", "TURN_LEFT", "UP", "DOWN"]
    p = apply_action((0.0, 0.0, 10.0, 0.0), Action.FORWARD)
    assert p == pytest.approx((5.0, 0.0, 10.0, 0.0))
    p = apply_action((0.0, 0.0, 10.0, 0.0), Action.TURN_LEFT)
    assert p == pytest.approx((0.0, 0.0, 10.0, math.pi / 6))
    p = apply_action((0.0, 0.0, 10.0, 0.0), Action.TURN_RIGHT)
    assert p[3] == pytest.approx(-math.pi / 6)
    assert apply_action((1.0, 2.0, 10.0, 0.3), Action.UP) == pytest.approx((1.0, 2.0, 12.0, 0.3))
    assert apply_action((1.0, 2.0, 10.0, 0.3), Action.DOWN) == pytest.approx((1.0, 2.0, 8.0, 0.3))
    assert apply_action((1.0, 2.0, 10.0, 0.3), Action.STOP) == (1.0, 2.0, 10.0, 0.3)
    # yaw wraps to (-pi, pi]: six left turns from 0 give pi, the seventh -5pi/6
    p = (0.0, 0.0, 0.0, 0.0)
    for _ in range(6):
        p = apply_action(p, 3)
    assert p[3] == pytest.approx(math.pi)
    assert apply_action(p, 3)[3] == pytest.approx(-5 * math.pi / 6)
    with pytest.raises(ValueError, match="unknown action 6"):
        apply_action(p, 6)


def test_teacher_rules():
    path = [(0.0, 0.0, 50.0), (10.0, 0.0, 50.0), (20.0, 0.0, 50.0), (30.0, 0.0, 50.0)]
    assert teacher_action((0.0, 0.0, 50.0, 0.0), path)[0] == Action.FORWARD
    assert teacher_action((0.0, 0.0, 50.0, math.pi / 2), path)[0] == Action.TURN_RIGHT
    assert teacher_action((0.0, 0.0, 50.0, -math.pi / 2), path)[0] == Action.TURN_LEFT
    # exactly 30 deg off is not more than 30 deg: forward
    assert teacher_action((0.0, 0.0, 50.0, math.pi / 6 - 1e-9), path)[0] == Action.FORWARD
    assert teacher_action((0.0, 0.0, 48.5, 0.0), path)[0] == Action.UP
    assert teacher_action((0.0, 0.0, 51.5, 0.0), path)[0] == Action.DOWN
    assert teacher_action((0.0, 0.0, 50.9, 0.0), path)[0] == Action.FORWARD  # |dz| <= 1 m
    assert teacher_action((26.0, 0.0, 50.0, 3.0), path)[0] == Action.STOP  # within 5 m of the end
    assert teacher_action((25.0, 0.0, 50.0, 0.0), path)[0] == Action.FORWARD  # exactly 5 m is not within


def test_teacher_never_looks_back():
    # a path that returns past its start: from the far end the nearest point (index 0) must not win
    path = [(0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (20.0, 0.0, 0.0), (10.0, 0.1, 0.0), (0.0, 0.2, 0.0), (-10.0, 0.2, 0.0)]
    action, idx = teacher_action((0.0, 0.0, 0.0, math.pi), path, index=3)
    assert idx == 4 and action == Action.FORWARD  # heading west towards (-10, 0.2)
    action, idx = teacher_action((0.0, 0.0, 0.0, math.pi), path, index=0)
    assert idx == 0 and action == Action.TURN_LEFT  # without the index it would head east, to point 1


def test_teacher_rollout_straight_and_turn():
    path = [(0.0, 0.0, 50.0), (10.0, 0.0, 50.0), (20.0, 0.0, 50.0), (30.0, 0.0, 50.0)]
    actions, poses = teacher_rollout((0.0, 0.0, 50.0, 0.0), path)
    # 5 forward moves reach x = 25 (5 m from the end, not within), a sixth reaches 30
    assert actions == [1] * 6 + [0]
    assert len(poses) == len(actions)
    assert poses[-1] == pytest.approx((30.0, 0.0, 50.0, 0.0))
    # facing north: three right turns (90 deg), then forward
    actions = teacher_actions((0.0, 0.0, 50.0, math.pi / 2), path)
    assert actions[:3] == [2, 2, 2] and actions[3] == 1 and actions[-1] == 0


def test_teacher_gives_up_after_max_actions():
    path = [(0.0, 0.0, 0.0), (5000.0, 0.0, 0.0)]
    actions = teacher_actions((0.0, 0.0, 0.0, 0.0), path, max_actions=20)
    assert len(actions) == 21 and actions[-1] != 0


def test_reference_path_like_released_code():
    ep = _episode([[0, 0, 60, 0, 0], [50, 0, 60, 0, 0], [50, 50, 60, 0, 0]], [50, 70, 60])
    path = E.reference_path(ep)
    assert path[0] == (0.0, 0.0, 60.0)
    gaps = [math.dist(a, b) for a, b in pairwise(path)]
    assert all(g > 5.0 for g in gaps)
    # strides are a hair under 5 m, so straight legs keep every other stride point (about 10 m apart)
    assert gaps[0] == pytest.approx(10.0, abs=0.01)
    assert path[-1] == pytest.approx((50.0, 70.0, 60.0))
    assert (50.0, 0.0, 60.0) in path and (50.0, 50.0, 60.0) in path
    # a final marker within 5 m of the last kept point is dropped, as the released code does
    ep2 = _episode([[0, 0, 60, 0, 0], [20, 0, 60, 0, 0]], [23, 0, 60])
    assert E.reference_path(ep2)[-1] == pytest.approx((20.0, 0.0, 60.0))


def test_reference_path_fixed_altitude_and_six_float_poses():
    ep = _episode([[0, 0, 80, 1, 0, 0], [0, 40, 95, 0, 1, 0]], [0, 60, 70])
    assert ep.start_pose()[3] == 0.0
    path = E.reference_path(ep, ground_level_m=12.0)
    assert {p[2] for p in path} == {62.0}
    assert E.start_pose(ep, 12.0) == (0.0, 0.0, 62.0, 0.0)
    assert E.fly_altitude(12.0) == 62.0 and E.FLY_ALT_AGL_M == 50.0
    actions, poses = E.episode_rollout(ep, ground_level_m=12.0)
    assert actions[:3] == [3, 3, 3]  # facing east, the path goes north
    assert all(a in (0, 1, 2, 3) for a in actions)  # fixed altitude: no up/down
    assert math.dist(poses[-1][:2], (0.0, 60.0)) < 5.0
    # human altitudes kept: the path climbs and descends, the teacher goes up/down
    assert {4, 5} & set(E.episode_actions(ep))


def test_filters():
    ok = _episode([[0, 0, 60, 0, 0], [100, 0, 60, 0, 0]], [120, 0, 60], dist_marker=30.0)
    assert E.filter_reason(ok, 10.0) is None
    far = _episode([[0, 0, 60, 0, 0], [100, 0, 60, 0, 0]], [120, 0, 60], dist_marker=30.5)
    assert "dist_marker_to_target" in E.filter_reason(far, 10.0)
    # 2.6 km straight: 520 forward moves > 500 actions
    long = _episode([[0, 0, 60, 0, 0], [2600, 0, 60, 0, 0]], [2605, 0, 60])
    assert "500" in E.filter_reason(long, 10.0)
    # 2.49 km: 498 forward + STOP = 499 actions, kept
    edge = _episode([[0, 0, 60, 0, 0], [2490, 0, 60, 0, 0]], [2495, 0, 60])
    assert len(E.episode_actions(edge, 10.0)) <= 500
    assert E.filter_reason(edge, 10.0) is None
    assert E.keep_episodes([ok, far, long, edge], {"birmingham_block_1": 10.0}) == [ok, edge]


def test_hett_labels():
    assert progress_label((0, 0), (0, 0)) == 1.0
    assert progress_label((0, 0), (60, 80)) == 0.0  # 100 m away
    assert progress_label((0, 0), (30, 40)) == pytest.approx(0.5)
    assert progress_label((0, 0), (300, 400)) == 0.0
    s, c = relative_heading_sincos((0, 0, 50, 0.0), (0, 10))  # goal to the left (north while facing east)
    assert (s, c) == pytest.approx((1.0, 0.0))
    s, c = relative_heading_sincos((0, 0, 50, math.pi / 2), (10, 0))  # facing north, goal east: to the right
    assert (s, c) == pytest.approx((-1.0, 0.0), abs=1e-12)
    frame = NavFrame(x_min=100.0, y_max=500.0, ground_level_m=0.0)
    lab = hett_labels((150.0, 300.0, 60.0, 0.0), (100.0 + 0.5 * 410, 500.0 - 0.9 * 410), frame)
    assert (lab.goal_u, lab.goal_v) == pytest.approx((0.5, 0.9))
    assert lab.goal_cell == 4 * 5 + 2
    assert grid_cell((0.0, 0.0)) == 0 and grid_cell((0.999, 0.999)) == 24 and grid_cell((1.0, 1.0)) == 24
    assert grid_cell((0.99, 0.01)) == 4


def test_interpolate_path_directly():
    path = E.interpolate_path([(0.0, 0.0, 0.0), (0.0, 30.0, 0.0)], (0.0, 30.0, 4.0))
    assert path[0] == (0.0, 0.0, 0.0) and path[-1] == pytest.approx((0.0, 30.0, 0.0), abs=0.02)
    with pytest.raises(ValueError, match="step_m"):
        E.interpolate_path([(0.0, 0.0, 0.0)], (1.0, 0.0, 0.0), step_m=0.0)
