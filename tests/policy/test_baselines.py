"""Baselines: Human and Oracle rows, Random, the learned Seq2Seq / CMA / MGP, their checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hett_uav.citynav.teacher import Action
from hett_uav.policy.baseline_models import ActionPolicy, BaselineConfig, BaselineError, MGPNet, build_baseline
from hett_uav.policy.baselines import BaselineTrainConfig, BaselineTrainer, make_agent, nav_maps_along
from hett_uav.policy.checkpoint import load_checkpoint, save_checkpoint
from hett_uav.policy.dagger import TrainError
from hett_uav.policy.evaluate import evaluate
from hett_uav.policy.text import Vocabulary

from .fake_city import INSTRUCTIONS, make_bench


@pytest.fixture(scope="module")
def bench():
    return make_bench(n_train=4, n_val=4)


def test_human_ends_at_the_end_of_the_reference_path(bench):
    tasks = bench.tasks("val_unseen")
    rep = evaluate(make_agent("human"), bench, tasks, "val_unseen")
    assert len(tasks) == 4 and [e["episode_id"] for e in rep["episodes"]] == [t.episode_id for t in tasks]
    for t, ep in zip(tasks, rep["episodes"], strict=True):
        end = t.reference_path()[-1]
        assert ep["trajectory"][-1][:2] == pytest.approx(end[:2], abs=1e-3)
        marker = t.episode.final_marker_xyz
        assert ep["ne_m"] == pytest.approx(np.hypot(end[0] - t.target_xy[0], end[1] - t.target_xy[1]), abs=1e-3)
        assert np.hypot(end[0] - marker[0], end[1] - marker[1]) < 10.0


def test_oracle_flies_straight_and_stops_on_the_target(bench):
    rep = evaluate(make_agent("oracle"), bench, bench.tasks("val_unseen"), "val_unseen")
    assert len(rep["episodes"]) == rep["summary"]["all"]["n"] == 4
    assert rep["summary"]["all"]["sr_pct"] == 100.0
    assert rep["summary"]["all"]["spl_pct"] == pytest.approx(100.0)
    assert all(e["ne_m"] < 1e-6 for e in rep["episodes"])


def test_random_is_seeded_per_episode(bench):
    tasks = bench.tasks("val_unseen")
    a = evaluate(make_agent("random", seed=1), bench, tasks, "val_unseen", batch_size=4)["episodes"]
    b = evaluate(make_agent("random", seed=1), bench, tasks, "val_unseen", batch_size=1)["episodes"]
    c = evaluate(make_agent("random", seed=2), bench, tasks, "val_unseen")["episodes"]
    assert len(a) == len(b) == len(c) == len(tasks) == 4
    assert [e["trajectory"] for e in a] == [e["trajectory"] for e in b]
    assert [e["trajectory"] for e in a] != [e["trajectory"] for e in c]
    for e in a:
        assert all(p["action"] in range(6) for p in e["predictions"])
        assert e["predictions"][-1]["action"] == int(Action.STOP) or len(e["predictions"]) == 501


@pytest.mark.parametrize("kind", ["seq2seq", "cma"])
def test_action_policies_shapes_and_masking(kind):
    torch.manual_seed(0)
    net = build_baseline(BaselineConfig(kind=kind, d=32, text_dim=16, text_buckets=64), Vocabulary.build(INSTRUCTIONS))
    assert isinstance(net, ActionPolicy)
    views = torch.rand(2, 5, 4, 32, 32)
    prev = torch.randint(0, 7, (2, 5))
    out = net(views, prev, INSTRUCTIONS[:2], torch.ones(2, 5, dtype=torch.bool))
    assert out.shape == (2, 5, 6)
    # padding tokens of a shorter instruction do not change its logits
    solo = net(views[:1], prev[:1], INSTRUCTIONS[:1], torch.ones(1, 5, dtype=torch.bool))
    pair = net(views[:1].expand(2, -1, -1, -1, -1), prev[:1].expand(2, -1), [INSTRUCTIONS[0], INSTRUCTIONS[2] * 3],
               torch.ones(2, 5, dtype=torch.bool))
    torch.testing.assert_close(solo[0], pair[0], atol=1e-5, rtol=1e-5)


def test_mgp_maps_and_goal(bench):
    task = bench.tasks("val_unseen")[0]
    maps = nav_maps_along(task, [task.start, (task.start[0] + 50, task.start[1], task.start[2], 0.0)])
    assert maps.shape == (2, 3, 120, 120) and maps.dtype == np.uint8
    assert maps[1, 1].sum() > maps[0, 1].sum()  # explored area grows
    assert maps[0, 2].sum() > 0  # the landmark is drawn
    net = MGPNet(BaselineConfig(kind="mgp", d=32, text_dim=16, text_buckets=64), Vocabulary.build(INSTRUCTIONS))
    g = net(torch.from_numpy(maps).float(), [task.instruction] * 2)
    assert g.shape == (2, 2) and bool(((g > 0) & (g < 1)).all())


@pytest.mark.parametrize("kind", ["mgp", "seq2seq"])
def test_baseline_training_lowers_its_loss_and_round_trips(bench, tmp_path, kind):
    torch.manual_seed(0)
    cfg = BaselineTrainConfig(kind=kind, out=str(tmp_path / kind), iterations=1, episodes_per_iter=4,
                              steps_per_iter=0, batch_size=4, lr=3e-3, progress=False, max_train_actions=40,
                              model={"d": 32, "text_dim": 16, "text_buckets": 64})
    tr = BaselineTrainer(cfg, bench=bench)
    tr.buffer = tr.teacher_rollouts(range(4))
    assert all(r.feats is not None and len(r.feats) == len(r.poses) for r in tr.buffer)
    torch.manual_seed(1)
    before = tr.batch_loss(tr.buffer, np.random.default_rng(0)).item()
    tr.train_steps(30, np.random.default_rng(1))
    after = tr.batch_loss(tr.buffer, np.random.default_rng(0)).item()
    assert after < 0.8 * before, (before, after)
    students = tr.student_rollouts([0, 1])
    assert len(students) == 2 and all(len(s.feats) == len(s.poses) for s in students)
    if kind == "seq2seq":
        assert all(len(s.actions) == len(s.prev_actions) == len(s.poses) for s in students)
    p = save_checkpoint(tmp_path / "b.safetensors", tr.model)
    back = load_checkpoint(p, kind=kind)
    assert back.kind == kind and back.policy_config is None and back.model.config == tr.model.config
    for k, v in tr.model.state_dict().items():
        torch.testing.assert_close(v, back.model.state_dict()[k])


@pytest.mark.parametrize("kind", ["mgp", "cma"])
def test_baseline_fit_writes_the_shared_checkpoints_and_resumes(bench, tmp_path, kind):
    """The baselines run the shared loop: best and last in the one format, train_log.json, a resume that
    restores the optimizer, the buffer (with the teacher's action labels) and continues."""
    cfg = dict(kind=kind, out=str(tmp_path / kind), iterations=1, episodes_per_iter=4, steps_per_iter=3,
               batch_size=2, lr=1e-3, progress=False, max_train_actions=20, val_episodes=2, ema_decay=0.5,
               model={"d": 16, "text_dim": 8, "text_buckets": 32})
    out = BaselineTrainer(BaselineTrainConfig(**cfg), bench=bench).fit(log=None)
    run = tmp_path / kind
    best = load_checkpoint(run / "best.safetensors", kind=kind)
    last = load_checkpoint(run / "last.safetensors", kind=kind)
    assert out["best"] == str(run / "best.safetensors") and best.meta["iteration"] == 0
    assert any(k.startswith("optim/") for k in last.extra_tensors)
    assert any(k.startswith("ema/") for k in last.extra_tensors)
    assert ("buffer/actions" in last.extra_tensors) == (kind == "cma")
    resumed = BaselineTrainer(BaselineTrainConfig(**{**cfg, "iterations": 2, "resume": True}), bench=bench)
    assert resumed.start_iteration == 1 and len(resumed.buffer) == 4  # iteration 0: teacher forcing only
    assert resumed.opt.state_dict()["state"], "optimizer state restored"
    if kind == "cma":
        want = {r.task: r for r in resumed.teacher_rollouts(range(4))}
        for r in resumed.buffer:
            np.testing.assert_array_equal(r.actions, want[r.task].actions)
    resumed.fit(log=None)
    assert len(resumed.buffer) > 8  # iteration 1 added teacher and student rollouts
    assert load_checkpoint(run / "last.safetensors", kind=kind).meta["iteration"] == 1
    with pytest.raises(TrainError, match="resume requested but .* does not exist"):
        BaselineTrainer(BaselineTrainConfig(**{**cfg, "out": str(tmp_path / "none"), "resume": True}), bench=bench)


def test_baseline_config_errors():
    """(A baseline checkpoint's wrong kind, corruption or absence: tests/policy/test_checkpoint_kinds.py.)"""
    with pytest.raises(BaselineError, match="unknown learned baseline"):
        BaselineConfig(kind="aerialvln")
    with pytest.raises(BaselineError, match="d = 0 is out of range"):
        BaselineConfig(kind="mgp", d=0)


def test_mgp_goal_warmup_lowers_the_goal_loss(bench, tmp_path):
    torch.manual_seed(0)
    cfg = BaselineTrainConfig(kind="mgp", out=str(tmp_path / "m"), progress=False, lr=3e-3,
                              model={"d": 32, "text_dim": 16, "text_buckets": 64})
    tr = BaselineTrainer(cfg, bench=bench)
    losses = tr.goal_warmup(40, np.random.default_rng(0))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    s2s = BaselineTrainer(BaselineTrainConfig(**{**cfg.to_dict(), "kind": "seq2seq"}), bench=bench)
    with pytest.raises(TrainError, match="seq2seq has no goal warm-up"):
        s2s.goal_warmup(1, np.random.default_rng(0))
    with pytest.raises(TrainError, match="d = 0 is out of range"):
        BaselineTrainConfig(kind="mgp", model={"d": 0})


@pytest.mark.parametrize("kind", ["seq2seq", "cma"])
def test_a_goal_warmup_for_a_baseline_without_one_is_refused_by_its_config(kind, tmp_path):
    """The refusal comes when the config is made, before any benchmark loads (no data root, no trainer)."""
    with pytest.raises(TrainError, match=f"the goal warm-up applies to hett and mgp, not {kind}"):
        BaselineTrainConfig(kind=kind, out=str(tmp_path / "m"), goal_warmup_steps=1)
    assert BaselineTrainConfig(kind="mgp", out=str(tmp_path / "m"), goal_warmup_steps=1).goal_warmup_steps == 1
