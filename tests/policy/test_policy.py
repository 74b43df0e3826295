"""The two-stage Policy: control rule, determinism, batching, and checkpoint round trips."""

from __future__ import annotations

import json
import math

import pytest
import torch

from hett_uav.citynav.navmap import NavFrame
from hett_uav.errors import HettError
from hett_uav.policy.checkpoint import CheckpointError, load_checkpoint, load_policy, save_checkpoint, sidecar_path
from hett_uav.policy.model import HettModel
from hett_uav.policy.policy import Policy, PolicyBatch, PolicyConfig, PolicyInputError

from .conftest import INSTRUCTIONS, make_obs, tiny_config

LANDMARKS = [[(0.0, 100.0), (40.0, 100.0), (40.0, 150.0), (0.0, 150.0)]]


def _fix_outputs(model: HettModel, goal_unit=None, progress=None, turn_rad=None) -> None:
    """Pin a head to a constant output: zero last-layer weights, bias = the inverse activation."""
    with torch.no_grad():
        if goal_unit is not None:
            model.goal_head[-1].weight.zero_()
            model.goal_head[-1].bias.copy_(torch.logit(torch.tensor(goal_unit)))
        if progress is not None:
            model.progress_head[-1].weight.zero_()
            model.progress_head[-1].bias.fill_(math.log(progress / (1 - progress)))
        if turn_rad is not None:
            model.heading_head[-1].weight.zero_()
            model.heading_head[-1].bias.copy_(torch.atanh(0.5 * torch.tensor([math.sin(turn_rad), math.cos(turn_rad)])))


def _run(policy: Policy, frame, n: int, pose=(50.0, 120.0, 60.0, 0.0), instruction=INSTRUCTIONS[0]):
    policy.reset(instruction, LANDMARKS, frame=frame)
    return [policy.step(make_obs(i), pose) for i in range(n)]


def test_coarse_stage_flies_up_to_50_m_towards_the_goal(model, frame):
    _fix_outputs(model, goal_unit=(0.9, 0.5), progress=0.1)
    d = _run(Policy(model), frame, 1, pose=(10.0, 95.0, 60.0, 1.0))[0]
    gx, gy = frame.unit_to_xy(0.9, 0.5)
    assert d.stage == "coarse" and not d.stop
    assert d.goal_xy_map == pytest.approx((gx, gy), abs=1e-4)
    assert math.hypot(d.target_xy_map[0] - 10.0, d.target_xy_map[1] - 95.0) == pytest.approx(50.0)
    assert d.target_yaw_rad == pytest.approx(math.atan2(gy - 95.0, gx - 10.0), abs=1e-6)
    assert d.target_z == 60.0


@pytest.mark.parametrize("mode,turn_deg,move_m,yaw_change_deg", [
    ("turn_move", 40.0, 5.0, 40.0), ("turn_move", 5.0, 5.0, 5.0),
    ("released", 40.0, 0.0, 40.0), ("released", 10.0, 5.0, 0.0), ("released", -20.0, 0.0, -20.0),
])
def test_fine_stage_rules(model, frame, mode, turn_deg, move_m, yaw_change_deg):
    x, y = 60.0, 100.0
    _fix_outputs(model, goal_unit=frame.xy_to_unit(x + 3.0, y), progress=0.2, turn_rad=math.radians(turn_deg))
    d = _run(Policy(model, PolicyConfig(fine_mode=mode)), frame, 1, pose=(x, y, 60.0, 0.5))[0]
    assert d.stage == "fine" and d.turn_rad == pytest.approx(math.radians(turn_deg), abs=1e-5)
    assert math.hypot(d.target_xy_map[0] - x, d.target_xy_map[1] - y) == pytest.approx(move_m, abs=1e-6)
    assert d.target_yaw_rad == pytest.approx(0.5 + math.radians(yaw_change_deg), abs=1e-5)


def test_fine_stage_latches_once_reached(model, frame):
    policy = Policy(model)
    _fix_outputs(model, goal_unit=frame.xy_to_unit(62.0, 100.0), progress=0.2)
    policy.reset(INSTRUCTIONS[0], LANDMARKS, frame=frame)
    assert policy.step(make_obs(0), (60.0, 100.0, 60.0, 0.0)).stage == "fine"
    _fix_outputs(model, goal_unit=(0.95, 0.95))  # far away now, but the fine stage has taken over
    assert policy.step(make_obs(1), (60.0, 100.0, 60.0, 0.0)).stage == "fine"


def test_stop_on_progress_and_after_max_steps(model, frame):
    _fix_outputs(model, goal_unit=(0.9, 0.9), progress=0.95)
    ds = _run(Policy(model, PolicyConfig(stop_threshold=0.9)), frame, 3)
    assert ds[0].stop and ds[0].stage == "stop" and ds[0].reason == "progress"
    assert ds[0].target_xy_map == (50.0, 120.0)
    assert ds[1] == ds[0] == ds[2]  # a finished episode keeps answering its stop decision

    ds = _run(Policy(model, PolicyConfig(stop_threshold=0.99, max_steps=4)), frame, 6)
    assert [d.stop for d in ds] == [False] * 4 + [True, True]
    assert ds[4].reason == "max_steps" and ds[4].step_index == 4


def test_single_stage_ablation_flies_to_its_goal_and_stops_there(vocab, frame):
    torch.manual_seed(0)
    model = HettModel(tiny_config(two_stage=False), vocab)
    _fix_outputs(model, goal_unit=(0.9, 0.9), progress=0.1, turn_rad=0.3)
    d = _run(Policy(model), frame, 1)[0]
    gx, gy = frame.unit_to_xy(0.9, 0.9)
    bearing = math.atan2(gy - 120.0, gx - 50.0)
    assert d.stage == "coarse" and not d.stop and d.target_yaw_rad == pytest.approx(bearing, abs=1e-5)
    assert math.hypot(d.target_xy_map[0] - 50.0, d.target_xy_map[1] - 120.0) == pytest.approx(50.0, abs=1e-6)
    # no refinement stage: within coarse_arrive_m of its goal it stops there, where a two-stage model turns fine
    _fix_outputs(model, goal_unit=frame.xy_to_unit(52.0, 121.0))
    d = _run(Policy(model), frame, 2)
    assert d[0].stop and d[0].reason == "goal" and d[0].target_xy_map == (50.0, 120.0) and d[1] == d[0]


def test_decisions_are_deterministic_and_batch_matches_single(model, frame):
    poses = [(50.0 + 7 * i, 120.0 - 3 * i, 60.0, 0.2 * i) for i in range(4)]
    frames = [frame, NavFrame(0.0, 400.0, 4.5)]

    def single(k):
        p = Policy(model, PolicyConfig(stop_threshold=1.0))
        p.reset(INSTRUCTIONS[k], LANDMARKS, frame=frames[k])
        return [p.step(make_obs(10 * k + i), poses[i]) for i in range(4)]

    a, b = single(0), single(0)
    assert a == b
    batch = PolicyBatch(model, PolicyConfig(stop_threshold=1.0))
    batch.reset(INSTRUCTIONS[:2], [LANDMARKS, LANDMARKS], frames)
    rows = [batch.step([make_obs(i), make_obs(10 + i)], [poses[i], poses[i]]) for i in range(4)]
    for k, ref in enumerate((a, single(1))):
        for i in range(4):
            got = rows[i][k]
            assert got.stage == ref[i].stage
            assert got.goal_unit == pytest.approx(ref[i].goal_unit, abs=1e-5)
            assert got.progress == pytest.approx(ref[i].progress, abs=1e-5)
            assert got.turn_rad == pytest.approx(ref[i].turn_rad, abs=1e-4)


def test_bad_inputs_raise_policy_errors(model, frame):
    policy = Policy(model)
    with pytest.raises(PolicyInputError, match="before reset"):
        policy.step(make_obs(0), (0, 0, 0, 0))
    policy.reset(INSTRUCTIONS[0], LANDMARKS, frame=frame)
    obs = make_obs(0)
    obs.rgb = obs.rgb[:100]
    with pytest.raises(PolicyInputError, match="rgb must be"):
        policy.step(obs, (0, 0, 0, 0))
    with pytest.raises(PolicyInputError, match="pose 0"):
        policy.step(make_obs(0), (0, 0, 0))
    with pytest.raises(PolicyInputError, match="fine_mode"):
        PolicyConfig(fine_mode="zigzag")
    with pytest.raises(HettError, match="polygon 0"):
        policy.reset(INSTRUCTIONS[0], [[(0.0, 0.0)]], frame=frame)


def test_checkpoint_round_trip_gives_identical_decisions(model, frame, tmp_path):
    cfg = PolicyConfig(stop_threshold=0.97, fine_mode="released")
    path = save_checkpoint(tmp_path / "ck.safetensors", model, cfg, meta={"epoch": 3},
                           extra_tensors={"adam/step": torch.tensor([5.0])})
    ck = load_checkpoint(path)
    assert ck.meta == {"epoch": 3} and ck.policy_config == cfg
    assert torch.equal(ck.extra_tensors["adam/step"], torch.tensor([5.0]))
    assert ck.model.text.vocab.words == model.text.vocab.words
    before = _run(Policy(model, cfg), frame, 5)
    after = _run(load_policy(path), frame, 5)
    assert before == after
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temp files


def test_corrupt_or_mismatched_checkpoints_raise(model, vocab, tmp_path):
    path = save_checkpoint(tmp_path / "ck.safetensors", model)
    blob = bytearray(path.read_bytes())
    side = json.loads(sidecar_path(path).read_text())

    blob[len(blob) // 2] ^= 0xFF
    path.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(path)

    path.write_bytes(b"not a safetensors file")  # corrupt, with a sidecar that vouches for it
    import hashlib
    wrong_sha = hashlib.sha256(b"not a safetensors file").hexdigest()
    sidecar_path(path).write_text(json.dumps({**side, "tensors_sha256": wrong_sha}))
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        load_checkpoint(path)

    other = HettModel(tiny_config(d_model=48), vocab)
    save_checkpoint(tmp_path / "other.safetensors", other)
    good = json.loads(sidecar_path(tmp_path / "other.safetensors").read_text())
    save_checkpoint(path, model)
    fake = {**json.loads(sidecar_path(path).read_text()), "model_config": good["model_config"]}
    sidecar_path(path).write_text(json.dumps(fake))
    with pytest.raises(CheckpointError, match="was changed after the save"):
        load_checkpoint(path)

    sidecar_path(path).write_text("{ truncated")
    with pytest.raises(CheckpointError, match="JSON"):
        load_checkpoint(path)
    sidecar_path(path).unlink()
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="must end in .safetensors"):
        save_checkpoint(tmp_path / "ck.pt", model)


def test_installing_a_checkpoint_copies_a_verified_pair(model, frame, tmp_path):
    from hett_uav.policy.cli_train import install

    src = save_checkpoint(tmp_path / "run" / "best.safetensors", model, PolicyConfig(stop_threshold=0.9))
    dst = install(src, str(tmp_path / "assets" / "default"))
    assert dst == tmp_path / "assets" / "default.safetensors" and sidecar_path(dst).exists()
    assert _run(load_policy(dst), frame, 3) == _run(load_policy(src), frame, 3)
    assert not list((tmp_path / "assets").glob("*.new"))
    blob = bytearray(src.read_bytes())
    blob[-1] ^= 0xFF
    src.write_bytes(bytes(blob))  # a source that no longer matches its digest is not installed
    with pytest.raises(CheckpointError, match="digest"):
        install(src, str(dst))
    assert _run(load_policy(dst), frame, 3)  # the installed pair is untouched


def test_policy_restores_train_mode_and_uses_eval_batch_norm(model, frame):
    _fix_outputs(model, progress=0.1)
    ref = _run(Policy(model), frame, 2)
    model.train()
    got = _run(Policy(model), frame, 2)
    assert model.training
    assert got == ref


def test_nav_frame_from_bounds():
    class Bounds:
        x_min, y_max, ground_level_m = 1.0, 2.0, 3.0

    assert NavFrame.from_bounds(Bounds()) == NavFrame(1.0, 2.0, 3.0)
    with pytest.raises(HettError, match="ground_level_m"):
        NavFrame.from_bounds(object())
