"""One checkpoint format and one loader for every policy (issue 14): HETT and the learned baselines are
saved the same way and load without unpickling; the baselines' earlier format still loads; the shipped
default checkpoint loads and flies as it did before the format covered baselines."""

from __future__ import annotations

import hashlib
import json
import pickle

import pytest
import torch
from safetensors.torch import save

from hett_uav.citynav.navmap import NavFrame
from hett_uav.policy.baseline_models import BaselineConfig, build_baseline
from hett_uav.policy.checkpoint import (
    CheckpointError,
    default_checkpoint_path,
    load_checkpoint,
    load_policy,
    save_checkpoint,
    sidecar_path,
)
from hett_uav.policy.text import Vocabulary

from .conftest import INSTRUCTIONS, make_obs

SMALL = {"d": 16, "text_dim": 8, "text_buckets": 32, "max_tokens": 16}


@pytest.fixture
def no_unpickling(monkeypatch):
    """Loading must not unpickle anything: pickle and torch.load raise while it runs."""
    def refuse(*a, **k):
        raise AssertionError("a checkpoint load unpickled something")

    for mod, name in ((pickle, "load"), (pickle, "loads"), (torch, "load")):
        monkeypatch.setattr(mod, name, refuse)


@pytest.mark.parametrize("kind", ["mgp", "seq2seq", "cma"])
def test_every_kind_saves_and_loads_the_same_way(tmp_path, kind, model, no_unpickling):
    torch.manual_seed(0)
    net = build_baseline(BaselineConfig(kind=kind, **SMALL), Vocabulary.build(INSTRUCTIONS))
    p = save_checkpoint(tmp_path / f"{kind}.safetensors", net, meta={"iteration": 3})
    side = json.loads(sidecar_path(p).read_text())
    assert (side["format"], side["version"], side["kind"], side["policy_config"]) == ("hett-policy", 2, kind, None)
    ck = load_checkpoint(p, kind=kind)
    assert ck.kind == kind and ck.meta == {"iteration": 3} and not ck.model.training
    for k, v in net.state_dict().items():
        assert torch.equal(v, ck.model.state_dict()[k])
    assert load_checkpoint(p, kind=None).kind == kind
    with pytest.raises(CheckpointError, match=f"{kind}.safetensors holds a {kind} policy, not hett"):
        load_checkpoint(p)  # the default asks for HETT, as every HETT caller does
    h = save_checkpoint(tmp_path / "hett.safetensors", model)
    assert json.loads(sidecar_path(h).read_text())["kind"] == "hett"
    assert load_checkpoint(h).kind == "hett"
    with pytest.raises(CheckpointError, match="holds a hett policy, not mgp"):
        load_checkpoint(h, kind="mgp")


def test_a_corrupt_or_missing_baseline_checkpoint_is_refused(tmp_path):
    p = save_checkpoint(tmp_path / "m.safetensors", build_baseline(BaselineConfig(kind="mgp", **SMALL),
                                                                   Vocabulary.build(INSTRUCTIONS)))
    p.write_bytes(p.read_bytes() + b"x")
    with pytest.raises(CheckpointError, match=r"m.safetensors: tensors do not match the sidecar m.json \(sha256"):
        load_checkpoint(p, kind=None)
    with pytest.raises(CheckpointError, match="checkpoint file .*none.safetensors does not exist"):
        load_checkpoint(tmp_path / "none.safetensors", kind="mgp")


def test_an_edited_kind_or_config_no_longer_matches(tmp_path):
    net = build_baseline(BaselineConfig(kind="seq2seq", **SMALL), Vocabulary.build(INSTRUCTIONS))
    p = save_checkpoint(tmp_path / "s.safetensors", net)
    side = json.loads(sidecar_path(p).read_text())
    sidecar_path(p).write_text(json.dumps(dict(side, kind="cma")))
    with pytest.raises(CheckpointError, match="s.json: its model/policy config .* was changed after the save"):
        load_checkpoint(p, kind=None)
    sidecar_path(p).write_text(json.dumps(dict(side, kind="aerialvln")))
    with pytest.raises(CheckpointError, match="s.json: unknown policy kind 'aerialvln'"):
        load_checkpoint(p, kind=None)
    sidecar_path(p).write_text(json.dumps(dict(side, format="something-else")))
    with pytest.raises(CheckpointError, match="s.json: 'format' is 'something-else'"):
        load_checkpoint(p, kind=None)


def _legacy_baseline_pair(path, net) -> None:
    """A pair as the baselines wrote them before this format covered them ("hett-baseline", version 1)."""
    blob = save({k: v.detach().contiguous() for k, v in net.state_dict().items()})
    path.write_bytes(blob)
    side = {"format": "hett-baseline", "version": 1, "config": net.config.to_dict(),
            "vocab": net.instruction.vocab.to_json(), "tensors_sha256": hashlib.sha256(blob).hexdigest(),
            "meta": {"train_config": {"kind": net.config.kind}}}
    sidecar_path(path).write_text(json.dumps(side))


def test_baseline_checkpoints_of_the_earlier_format_still_load(tmp_path, no_unpickling):
    torch.manual_seed(1)
    net = build_baseline(BaselineConfig(kind="mgp", **SMALL), Vocabulary.build(INSTRUCTIONS))
    p = tmp_path / "old.safetensors"
    _legacy_baseline_pair(p, net)
    ck = load_checkpoint(p, kind="mgp")
    assert ck.kind == "mgp" and ck.meta["train_config"] == {"kind": "mgp"}
    for k, v in net.state_dict().items():
        assert torch.equal(v, ck.model.state_dict()[k])
    with pytest.raises(CheckpointError, match="old.safetensors holds a mgp policy, not cma"):
        load_checkpoint(p, kind="cma")
    p.write_bytes(p.read_bytes()[:-4])
    with pytest.raises(CheckpointError, match="old.safetensors: tensors do not match the sidecar old.json"):
        load_checkpoint(p, kind="mgp")
    side = json.loads(sidecar_path(p).read_text())
    sidecar_path(p).write_text(json.dumps(dict(side, version=7)))
    with pytest.raises(CheckpointError, match="old.json: a 'hett-baseline' sidecar of version 7 .* retrain it"):
        load_checkpoint(p, kind="mgp")


#: What the shipped default decided on this fixed input when it was trained (stage, goal x, y, target x, y,
#: target yaw, turn, progress); regenerate only together with a retrained default (the view-path default of
#: scripts/train_default.sh: view_encoder "viewpath" trained on 36 maps, memory "off", tune-stop's threshold;
#: phase-2 seed 1).
DEFAULT_DECISIONS = [
    ("coarse", 168.640, 215.461, 88.641, 100.984, 0.96086, -0.52387, 0.04012),
    ("coarse", 166.709, 215.935, 116.732, 142.347, 0.97421, -1.90688, 0.08437),
    ("coarse", 166.706, 215.933, 144.823, 183.710, 0.97422, -1.95447, 0.08331),
    ("coarse", 165.275, 216.366, 165.275, 216.366, 1.01128, -2.20625, 0.22905),
    ("fine", 164.267, 216.796, 166.468, 211.511, -1.32982, -2.34110, 0.46713),
    ("fine", 164.268, 216.797, 161.483, 211.115, -3.06235, -1.73253, 0.34741),
    ("fine", 164.268, 216.797, 164.645, 214.989, 0.88630, -2.33453, 0.45827),
    ("fine", 164.268, 216.797, 165.227, 210.023, -1.45406, -2.34036, 0.46148),
]


def test_the_shipped_default_loads_and_decides_as_it_did(no_unpickling):
    path = default_checkpoint_path()
    assert path is not None, "the shipped HETT checkpoint (hett_uav/assets) is missing"
    side = json.loads(sidecar_path(path).read_text())
    assert side["version"] == 2 and side["kind"] == "hett"
    assert side["model_config"]["view_encoder"] == "viewpath" and side["policy_config"]["memory"] == "off"
    tuning = side["meta"]["stop_tuning"]  # the threshold is tune-stop's, on the whole val_unseen split
    assert tuning["split"] == "val_unseen" and tuning["episodes"] >= 1000
    assert tuning["stop_threshold"] == side["policy_config"]["stop_threshold"] < 0.92
    assert load_checkpoint(path).kind == "hett" and load_checkpoint(path).model.darknet is None
    policy = load_policy(path)
    policy.reset("the grey car parked south of the first row of the parking lot",
                 [[(150.0, 260.0), (210.0, 260.0), (210.0, 220.0), (150.0, 220.0)]], frame=NavFrame(0.0, 410.0, 10.0))
    pose = (60.0, 60.0, 60.0, 0.3)
    for k, want in enumerate(DEFAULT_DECISIONS):
        d = policy.step(make_obs(k), pose)
        got = (d.stage, *d.goal_xy_map, *d.target_xy_map, d.target_yaw_rad, d.turn_rad, d.progress)
        assert got[0] == want[0] and not d.stop, (k, got)
        assert got[1:5] == pytest.approx(want[1:5], abs=2e-3), (k, got)
        assert got[5:] == pytest.approx(want[5:], abs=2e-5), (k, got)
        pose = (*d.target_xy_map, d.target_z, d.target_yaw_rad)
