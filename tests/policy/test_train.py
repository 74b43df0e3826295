"""DAgger training: the teacher's labels, the rollouts, a loss that goes down, resuming."""

from __future__ import annotations

import json
import math
from itertools import pairwise

import numpy as np
import pytest
import torch

from hett_uav.citynav.formats import Episode
from hett_uav.citynav.tasks import make_task
from hett_uav.policy.checkpoint import load_checkpoint
from hett_uav.policy.train import (
    Rollout,
    TrainConfig,
    Trainer,
    TrainError,
    buffer_from_tensors,
    buffer_to_tensors,
    near_target_walk,
    teacher_forced_poses,
    teacher_labels,
)

from .fake_city import TINY, make_bench


def _task(traj, target=(100.0, 360.0), marker=None):
    marker = marker or [target[0], target[1], 12.0]
    ep = Episode("cambridge", 3, [5], [0], ["the red car"], traj, [marker], [[target[0], target[1], 11.0]],
                 1.0, 0.0, "train_seen")
    return make_task(ep, [], 0.0, 410.0, 10.0)


def test_teacher_labels_hand_made():
    task = _task([[100.0, 310.0, 60.0, 0.0, 0.0]])
    # at (100, 310) facing east, the target (100, 360) is 50 m due north: a quarter turn left
    goal, heading, progress = teacher_labels(task, [(100.0, 310.0, 60.0, 0.0), (100.0, 360.0, 60.0, 1.0),
                                                    (100.0, 150.0, 60.0, math.pi / 2)])
    np.testing.assert_allclose(goal[0], [100.0 / 410.0, 50.0 / 410.0], atol=1e-6)
    np.testing.assert_allclose(heading[0], [1.0, 0.0], atol=1e-6)  # (sin, cos) of +90 deg
    assert progress[0] == pytest.approx(0.5)  # 1 - 50 / 100
    assert progress[1] == pytest.approx(1.0)  # on the target
    assert progress[2] == pytest.approx(0.0)  # 210 m away: clipped
    np.testing.assert_allclose(heading[2], [0.0, 1.0], atol=1e-6)  # facing north, target straight ahead
    np.testing.assert_allclose(goal[1], goal[0])  # the goal label does not depend on the pose


def test_goal_label_outside_frame_is_clipped():
    task = _task([[100.0, 310.0, 60.0, 0.0, 0.0]], target=(500.0, 450.0))
    goal, _, _ = teacher_labels(task, [(100.0, 310.0, 60.0, 0.0)])
    np.testing.assert_allclose(goal[0], [1.0, 0.0])


def test_teacher_forced_poses_follow_the_demonstration():
    traj = [[0.0, 200.0, 60.0, 0.0, 0.0], [200.0, 200.0, 60.0, 0.0, 0.0]]
    task = _task(traj, target=(205.0, 200.0), marker=[200.0, 200.0, 12.0])
    poses = teacher_forced_poses(task, spacing_m=50.0, max_states=20)
    xs = [p[0] for p in poses]
    assert poses[0] == task.start
    assert xs[:5] == pytest.approx([0.0, 50.0, 100.0, 150.0, xs[4]])
    assert xs[-1] == pytest.approx(200.0, abs=1e-6)
    assert all(p[2] == pytest.approx(60.0) for p in poses)  # ground 10 m + 50 m
    assert all(abs(p[3]) < 1e-6 for p in poses[1:])  # facing east, the direction of travel
    few = teacher_forced_poses(task, spacing_m=10.0, max_states=5)
    assert len(few) == 5 and few[0] == poses[0] and few[-1][0] == pytest.approx(200.0)


def _config(tmp_path, **kw):
    base = dict(out=str(tmp_path / "run"), iterations=1, episodes_per_iter=4, steps_per_iter=25, batch_size=4,
                lr=2e-3, model=TINY, val_episodes=3, progress=False, seed=1)
    return TrainConfig(**{**base, **kw})


def test_tiny_training_run_lowers_its_loss(tmp_path):
    torch.set_num_threads(1)
    bench = make_bench()
    tr = Trainer(_config(tmp_path), bench=bench)
    ids = tr.iteration_tasks(0)
    fixed = tr.teacher_rollouts(ids)
    assert len(fixed) == len(ids) == 4
    assert all(r.feats is not None and r.feats.dtype == torch.float16 for r in fixed)
    before = tr.loss_on(fixed)
    tr.buffer.extend(fixed)
    tr.train_steps(40, np.random.default_rng(0))
    after = tr.loss_on(fixed)
    assert after < 0.7 * before, (before, after)


def test_student_rollouts_record_every_decision_with_its_features(tmp_path):
    bench = make_bench()
    tr = Trainer(_config(tmp_path, policy={"max_steps": 4}), bench=bench)
    rolls = tr.student_rollouts([0, 1, 2])
    assert [r.task for r in rolls] == [0, 1, 2]
    for r in rolls:
        assert 1 <= len(r.poses) <= 4
        assert r.feats.shape == (len(r.poses), TINY["visual_channels"], 7, 7)
        # the recorded features are the frozen encoder's output for the recorded poses
        task = tr.train_tasks[r.task]
        again, _ = tr._visual(task, tr.render_views(task, r.poses), r.poses)
        torch.testing.assert_close(again.float(), r.feats.float(), atol=2e-3, rtol=1e-2)


def test_fit_writes_checkpoints_and_resumes(tmp_path):
    bench = make_bench()
    cfg = _config(tmp_path, iterations=1, steps_per_iter=3)
    out = Trainer(cfg, bench=bench).fit(log=None)
    run = tmp_path / "run"
    best = load_checkpoint(run / "best.safetensors")
    assert best.policy_config.stop_threshold == pytest.approx(out["stop_threshold"])
    last = load_checkpoint(run / "last.safetensors")
    assert any(k.startswith("optim/") for k in last.extra_tensors)
    assert last.meta["iteration"] == 0
    log = json.loads((run / "train_log.json").read_text())
    assert len(log["history"]) == 1 and "val" in log["history"][0]

    resumed = Trainer(_config(tmp_path, iterations=2, steps_per_iter=3, resume=True), bench=bench)
    assert resumed.start_iteration == 1
    assert len(resumed.buffer) == log["history"][0]["buffer_rollouts"]
    assert resumed.opt.state_dict()["state"], "optimizer state restored"
    for k, v in resumed.model.state_dict().items():
        torch.testing.assert_close(v, last.model.state_dict()[k])
    resumed.fit(log=None)
    assert load_checkpoint(run / "last.safetensors").meta["iteration"] == 1


def test_resume_without_a_checkpoint_is_refused(tmp_path):
    with pytest.raises(TrainError, match="does not exist"):
        Trainer(_config(tmp_path, resume=True), bench=make_bench())


def test_buffer_round_trip():
    rs = [Rollout(3, np.random.rand(4, 4), "teacher"), Rollout(1, np.random.rand(2, 4), "student")]
    back = buffer_from_tensors(buffer_to_tensors(rs))
    assert [(r.task, r.kind) for r in back] == [(3, "teacher"), (1, "student")]
    np.testing.assert_allclose(back[0].poses, rs[0].poses)


@pytest.mark.parametrize("bad, match", [({"iterations": 0}, "iterations"), ({"lr": -1.0}, "lr"),
                                        ({"teacher_spacing_m": 0.0}, "spacing")])
def test_bad_config_is_refused(bad, match):
    with pytest.raises(TrainError, match=match):
        TrainConfig(**bad)
    with pytest.raises(TrainError, match="unknown"):
        TrainConfig.from_dict({"iterationz": 3})


def test_shifted_goal_sample_moves_landmarks_and_goal_together():
    from hett_uav.policy.train import shifted_goal_sample

    task = _task([[100.0, 310.0, 60.0, 0.0, 0.0]], target=(120.0, 330.0))
    task.landmarks = [[(100.0, 300.0), (110.0, 300.0), (110.0, 290.0)]]
    rng = np.random.default_rng(0)
    for _ in range(20):
        polys, goal = shifted_goal_sample(task, rng)
        gx, gy = task.frame.unit_to_xy(*goal)
        dx, dy = polys[0][0][0] - 100.0, polys[0][0][1] - 300.0
        assert (gx - 120.0, gy - 330.0) == pytest.approx((dx, dy), abs=1e-3)  # one offset for both
        assert 0.0 <= goal.min() and goal.max() <= 1.0


def test_goal_warmup_lowers_the_goal_loss(tmp_path):
    tr = Trainer(_config(tmp_path, lr=3e-3, goal_warmup_batch=4), bench=make_bench())
    losses = tr.goal_warmup(150, np.random.default_rng(0))
    assert len(losses) == 150
    assert np.mean(losses[-20:]) < 0.75 * np.mean(losses[:20])


def test_goal_aux_keeps_the_warmed_up_goal_skill_through_dagger_steps(tmp_path):
    """DAgger steps on a few rollouts drift the coarse stage's goal on translated problems; the aux term
    (goal_aux_batch) holds it near what the warm-up reached."""
    torch.set_num_threads(1)
    from hett_uav.policy.train import shifted_goal_sample

    def goal_loss_after(aux: int) -> tuple[float, float]:
        torch.manual_seed(0)
        tr = Trainer(_config(tmp_path / f"aux{aux}", lr=3e-3, goal_warmup_batch=8, goal_aux_batch=aux),
                     bench=make_bench())
        tr.goal_warmup(150, np.random.default_rng(0))
        probe_rng = np.random.default_rng(7)
        tasks = [tr.train_tasks[i % len(tr.train_tasks)] for i in range(16)]
        samples = [shifted_goal_sample(t, probe_rng) for t in tasks]
        with torch.no_grad():
            warmed = float(tr.goal_loss(tasks, samples))
        tr.buffer.extend(tr.teacher_rollouts(tr.iteration_tasks(0)))
        tr.train_steps(60, np.random.default_rng(1))
        with torch.no_grad():
            return warmed, float(tr.goal_loss(tasks, samples))

    warmed, plain = goal_loss_after(0)
    _, kept = goal_loss_after(8)
    assert kept < plain, (warmed, plain, kept)


def test_ema_weights_are_applied_for_rollouts_and_kept_through_a_resume(tmp_path):
    torch.set_num_threads(1)
    cfg = _config(tmp_path, ema_decay=0.9, iterations=2, steps_per_iter=6)
    tr = Trainer(cfg, bench=make_bench())
    tr.buffer.extend(tr.teacher_rollouts(tr.iteration_tasks(0)))
    tr.train_steps(6, np.random.default_rng(0))
    name, live = next((n, p.detach().clone()) for n, p in tr.model.named_parameters() if p.requires_grad)
    assert tr.ema.started and not torch.equal(tr.ema.tensors[name], live)  # the average lags the raw weights
    with tr.ema.applied(tr.model):
        assert torch.equal(dict(tr.model.named_parameters())[name], tr.ema.tensors[name])
    assert torch.equal(dict(tr.model.named_parameters())[name], live)  # restored afterwards
    tr.save("best", 0, with_state=False)
    tr.save("last", 0, with_state=True)
    assert torch.equal(dict(load_checkpoint(tmp_path / "run" / "best.safetensors").model.named_parameters())[name],
                       tr.ema.tensors[name])
    back = Trainer(TrainConfig(**{**cfg.to_dict(), "resume": True}), bench=make_bench())
    assert torch.equal(dict(back.model.named_parameters())[name], live)
    assert torch.equal(back.ema.tensors[name], tr.ema.tensors[name])
    with pytest.raises(TrainError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


def test_near_target_walk_geometry():
    task = _task([[0.0, 200.0, 60.0, 0.0, 0.0]], target=(205.0, 200.0))
    a = near_target_walk(task, np.random.default_rng(3), n_states=8, spread_m=30.0, step_m=5.0)
    b = near_target_walk(task, np.random.default_rng(3), n_states=8, spread_m=30.0, step_m=5.0)
    assert a == b and len(a) == 8
    assert math.dist(a[0][:2], task.target_xy) <= 75.0 + 1e-9  # at most 2.5 spread
    assert all(p[2] == task.start[2] for p in a)
    steps = [math.dist(p[:2], q[:2]) for p, q in pairwise(a)]
    assert steps == pytest.approx([5.0] * 7)
    for p, q in pairwise(a):  # each move goes along the yaw of the state it arrives at
        assert math.atan2(q[1] - p[1], q[0] - p[0]) == pytest.approx(q[3], abs=1e-9)
    always = near_target_walk(task, np.random.default_rng(4), n_states=6, p_face=1.0)
    for p, q in pairwise(always):  # facing the target before every move
        assert q[3] == pytest.approx(math.atan2(task.target_xy[1] - p[1], task.target_xy[0] - p[0]), abs=1e-9)


def test_heading_error_falls_with_training_on_walks(tmp_path):
    torch.set_num_threads(1)
    tr = Trainer(_config(tmp_path), bench=make_bench())
    rng = np.random.default_rng(0)
    tr.ensure_calibrated(list(range(len(tr.train_tasks))))
    walks = [tr.encode_rollout(tr.train_tasks[i % len(tr.train_tasks)], i % len(tr.train_tasks),
                               near_target_walk(tr.train_tasks[i % len(tr.train_tasks)], rng), "walk")
             for i in range(8)]
    before = tr.heading_error_deg(walks)
    assert 0.0 <= before <= 180.0
    tr.buffer = walks
    tr.train_steps(60, rng)
    after = tr.heading_error_deg(walks)
    assert after < 0.8 * before, (before, after)
    # the held-out form: rollouts index an explicit task list (its instruction, landmarks and labels),
    # not the training tasks
    t0 = tr.train_tasks[0]
    other = [make_task(t0.episode, [[(30.0, 30.0), (90.0, 30.0), (90.0, 90.0)]], t0.frame.x_min, t0.frame.y_max,
                       t0.frame.ground_level_m)]
    r = tr.encode_rollout(other[0], 0, near_target_walk(other[0], rng), "walk")
    batch, _ = tr.make_batch([r], other)
    want = other[0].frame.landmark_map(other[0].landmarks, tr.model.config.landmark_px)
    assert not np.array_equal(want, tr.landmark_map(0).numpy())
    np.testing.assert_array_equal(batch.landmark_map[0, 0].cpu().numpy(), want)
    assert 0.0 <= tr.heading_error_deg([r], other) <= 180.0


def test_a_frozen_encoder_stays_in_eval_mode_through_warm_up_and_validation(tmp_path):
    """Teacher features of a task first drawn after a goal warm-up or a validation come from the calibrated,
    eval-mode encoder: no batch statistics, and its running statistics do not drift (before the shared loop
    both left the Darknet in train mode until the next student rollout)."""
    torch.set_num_threads(1)
    tr = Trainer(_config(tmp_path, goal_warmup_batch=2, val_episodes=1, policy={"max_steps": 2}), bench=make_bench())
    tr.ensure_calibrated([0, 1])
    tr.goal_warmup(1, np.random.default_rng(0))
    assert not tr.darknet.training
    tr.validate()
    assert tr.model.training and not tr.darknet.training
    stats = [t.clone() for n, t in tr.darknet.state_dict().items() if "running" in n]
    (r,) = tr.teacher_rollouts([2])
    assert all(torch.equal(a, b) for a, b in zip(stats, [t for n, t in tr.darknet.state_dict().items()
                                                         if "running" in n], strict=True))
    tr.darknet.eval()
    again, _ = tr._visual(tr.train_tasks[2], tr.render_views(tr.train_tasks[2], r.poses), r.poses)
    torch.testing.assert_close(again.float(), r.feats.float())
