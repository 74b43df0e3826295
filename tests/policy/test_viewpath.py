"""The view path: heatmap geometry, rotation augmentation, token masking, save / load, the probe's
agent."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hett_uav.policy.text import Vocabulary
from hett_uav.policy.viewpath import (
    ViewPath,
    ViewPathConfig,
    ViewPathError,
    cell_offsets,
    heading_of,
    load_viewpath,
    rotate90,
    save_viewpath,
    target_cell,
    view_input,
)

TEXTS = ["the red car east of the hall", "a blue van parked beside a white one"]


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return ViewPath(ViewPathConfig(), Vocabulary.build(TEXTS)).eval()


def test_cells_and_headings_agree():
    g = 56
    cell = target_cell(20.0, 20.0, 50.0, g)  # 20 m ahead, 20 m to the left: a 45 deg left turn
    logits = torch.full((1, g * g), -10.0)
    logits[0, cell] = 10.0
    assert math.degrees(float(heading_of(logits, g)[0])) == pytest.approx(45.0, abs=2.0)
    assert target_cell(60.0, 0.0, 50.0, g) == -1  # out of view
    fwd, left = cell_offsets(g)
    assert (
        float(fwd[0]) > 0.98 and float(left[0]) > 0.98
    )  # cell 0 is the image's top-left: ahead, left


def test_rotation_moves_the_label_with_the_image():
    g = 56
    view = torch.zeros(1, 1, 2 * g, 2 * g)
    r, c = 10, 40
    view[0, 0, 2 * r : 2 * r + 2, 2 * c : 2 * c + 2] = 1.0
    cells = torch.tensor([r * g + c])
    for k in range(4):
        v, cl = rotate90(view, cells, k, g)
        rr, cc = divmod(int(cl[0]), g)
        assert float(v[0, 0, 2 * rr : 2 * rr + 2, 2 * cc : 2 * cc + 2].mean()) == 1.0
    assert int(rotate90(view, torch.tensor([-1]), 1, g)[1][0]) == -1


def test_padding_tokens_do_not_change_the_heatmap_and_save_load(net, tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    depth = rng.uniform(45.0, 50.0, (256, 256)).astype(np.float32)
    v = torch.from_numpy(view_input(rgb, depth, 50.0)).permute(2, 0, 1)[None]
    assert v.shape == (1, 4, 112, 112) and float(v[0, 3].max()) <= 0.51  # height / 10 m
    solo = net(v, net.tokenize(TEXTS[:1]))
    both = net(v.expand(2, -1, -1, -1), net.tokenize(TEXTS))
    assert solo.shape == (1, 56 * 56)
    assert torch.allclose(solo[0], both[0], atol=1e-5)
    assert not torch.allclose(both[0], both[1], atol=1e-4)  # the instruction conditions the map
    path = tmp_path / "vp.safetensors"
    save_viewpath(path, net, {"steps": 0})
    back = load_viewpath(path)
    assert torch.allclose(back(v, back.tokenize(TEXTS[:1])), solo, atol=1e-6)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ViewPathError):
        load_viewpath(path)


def test_config_is_checked():
    with pytest.raises(ViewPathError, match="2 x grid"):
        ViewPathConfig(image_px=100)
    with pytest.raises(ViewPathError, match="unknown"):
        ViewPathConfig.from_dict({"bogus": 1})


def test_cue_maps_light_the_described_car_and_not_the_asphalt():
    from hett_uav.policy.viewpath import cue_maps, cue_vector

    view = torch.zeros(1, 4, 112, 112)
    view[0, :3] = 0.35  # grey asphalt on the ground
    view[0, :3, 50:54, 60:66] = torch.tensor([168, 32, 30]).view(3, 1, 1) / 255.0  # a red car ...
    view[0, 3, 50:54, 60:66] = 0.15  # ... 1.5 m above the ground
    view[0, :3, 10:14, 10:16] = torch.tensor([168, 32, 30]).view(3, 1, 1) / 255.0  # red paint on the road
    m = cue_maps(view, cue_vector("the red car north of the hall")[None])[0]
    car, roof, band = m[0], m[1], m[3]
    assert float(car[52, 62]) > 0.9 and float(car[30, 30]) < 0.01 and float(roof.abs().max()) == 0.0
    assert float(band[52, 62]) > 0.9 and float(band[12, 12]) < 0.05  # paint is on the ground, the car is not
    view[0, :3, 80:100, 80:100] = torch.tensor([152, 74, 58]).view(3, 1, 1) / 255.0 * 0.9  # a shaded red roof
    view[0, 3, 80:100, 80:100] = 0.6
    roof_cue = cue_maps(view, cue_vector("the building with the red roof")[None])[0]
    assert float(roof_cue[0].abs().max()) == 0.0
    assert float(roof_cue[1, 90, 90]) > 0.9 and float(roof_cue[2, 90, 90]) > 0.9 and float(roof_cue[4, 90, 90]) > 0.9
    assert float(roof_cue[1, 30, 30]) < 0.01 and float(roof_cue[4, 52, 62]) < 0.05
    assert torch.equal(cue_vector("the park by the river"), torch.zeros(5))  # no colour: no cue


def test_hett_view_input_matches_view_input():
    from hett_uav.policy.model import preprocess_view
    from hett_uav.policy.viewpath import hett_view_input

    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    depth = np.full((256, 256), 50.0, np.float32)
    depth[64:128, 64:128] = 48.5  # a 1.5 m box under a camera 50 m above the ground
    want = torch.from_numpy(view_input(rgb, depth, 50.0)).permute(2, 0, 1).float()
    got = hett_view_input(preprocess_view(torch.from_numpy(rgb)[None], torch.from_numpy(depth)[None]),
                          torch.tensor([50.0]))[0]
    assert got.shape == want.shape
    assert float((got[:3] - want[:3]).abs().max()) < 3e-3  # the same area resize (cv2 rounds to uint8, float16)
    assert float((got[3] - want[3]).abs().mean()) < 0.01 and float(got[3, 40, 40]) == pytest.approx(0.15, abs=0.01)


def _hett_with_view_path():
    from hett_uav.policy.model import HettConfig, HettModel

    from .fake_city import TINY

    torch.manual_seed(0)
    cfg = HettConfig(**TINY, view_path=True, view_path_config={"cue_channels": True, "channels": 8})
    return HettModel(cfg, Vocabulary.build(TEXTS)).eval()


def test_hett_fine_stage_reads_the_heatmap_and_cached_logits_equal_the_view():
    from hett_uav.policy.model import HettBatch

    model = _hett_with_view_path()
    b, t = 2, 3
    tokens = model.tokenize(TEXTS)
    assert "vp_cue" in tokens and "word_ids" in tokens
    view = torch.rand(b, t, 4, 224, 224)
    view[:, :, 3] = 0.24  # depth 48 m
    pose = torch.rand(b, t, 5)
    pose[..., 2] = 0.5
    lm = torch.zeros(b, 1, 32, 32)
    mask = torch.ones(b, t, dtype=torch.bool)
    with torch.no_grad():
        raw = model(HettBatch(tokens, lm, view, pose, mask))
        vp_tok = {k: v.repeat_interleave(t, 0) for k, v in tokens.items()}
        logits = model.encode_heatmap(view.view(b * t, 4, 224, 224), torch.full((b * t,), 50.0), vp_tok)
        cached = model(HettBatch(tokens, lm, view, pose, mask, view_heatmap=logits.view(b, t, -1)))
        assert torch.allclose(raw.turn_rad, cached.turn_rad, atol=1e-5)
        moved = torch.roll(logits, 700, dims=1).view(b, t, -1)  # the heatmap says: elsewhere
        other = model(HettBatch(tokens, lm, view, pose, mask, view_heatmap=moved))
    assert not torch.allclose(other.turn_rad, cached.turn_rad, atol=1e-4)  # the heading reads it
    assert not torch.allclose(other.progress, cached.progress, atol=1e-6)  # and the progress (stop) head
    assert torch.allclose(other.goal, cached.goal)  # the coarse stage does not
    with pytest.raises(ValueError, match="tokenize"):
        model(HettBatch(model.text.tokenize(TEXTS), lm, view, pose, mask))


def test_hett_with_view_path_saves_loads_and_flies_a_step(tmp_path):
    from hett_uav.citynav.navmap import NavFrame
    from hett_uav.policy.checkpoint import load_policy, save_checkpoint

    from .conftest import make_obs

    model = _hett_with_view_path()
    assert model.estimate_flops()["step"] > 0
    path = save_checkpoint(tmp_path / "vp_hett.safetensors", model)
    frame = NavFrame(0.0, 410.0, 10.0)
    runs = []
    for policy in (load_policy(path), load_policy(path)):
        policy.reset(TEXTS[0], [[(0.0, 100.0), (40.0, 100.0), (40.0, 150.0)]], frame=frame)
        runs.append([policy.step(make_obs(i), (50.0, 120.0, 60.0, 0.0)) for i in range(3)])
    assert runs[0] == runs[1] and all(d.turn_rad is not None for d in runs[0])


@pytest.mark.parametrize("encoder", ["darknet", "viewpath"])
def test_trainer_loads_a_view_path_freezes_it_and_caches_its_heatmaps(tmp_path, encoder):
    from hett_uav.policy.train import TrainConfig, Trainer, TrainError, near_target_walk

    from .fake_city import TINY, make_bench

    torch.set_num_threads(1)
    bench = make_bench()
    instructions = [t.instruction for t in bench.tasks("train_seen")]
    torch.manual_seed(0)
    vp = ViewPath(ViewPathConfig(cue_channels=True, channels=8), Vocabulary.build(instructions))
    path = tmp_path / "vp.safetensors"
    save_viewpath(path, vp)
    cfg = TrainConfig(out=str(tmp_path / "run"), episodes_per_iter=2, steps_per_iter=1, batch_size=2, lr=1e-2,
                      model={**TINY, "view_encoder": encoder}, val_episodes=2, progress=False, seed=1,
                      view_path_init=str(path))
    tr = Trainer(cfg, bench=bench)
    assert tr.model.config.view_path and tr.model.config.view_path_config["channels"] == 8
    assert torch.equal(tr.model.viewpath.out.weight, vp.out.weight)
    assert (tr.model.darknet is None) == (encoder == "viewpath")
    rng = np.random.default_rng(0)
    tr.ensure_calibrated([0, 1])
    walks = [tr.encode_rollout(tr.train_tasks[i], i, near_target_walk(tr.train_tasks[i], rng, n_states=3), "walk")
             for i in range(2)]
    students = tr.student_rollouts([0, 1], batch=2)
    channels = 8 if encoder == "viewpath" else TINY["visual_channels"]
    for r in walks + students:
        assert r.heatmaps is not None and r.heatmaps.shape == (len(r.poses), 56 * 56)
        assert r.feats.shape == (len(r.poses), channels, 7, 7)
    # what the policy's hook recorded during the flight is what the encoders give for that view and instruction
    task = tr.train_tasks[students[0].task]
    feats, heat = tr._visual(task, tr.render_views(task, students[0].poses), students[0].poses)
    assert torch.allclose(heat.float(), students[0].heatmaps.float(), atol=2e-2)
    assert torch.allclose(feats.float(), students[0].feats.float(), atol=2e-2)
    batch, _ = tr.make_batch(walks)
    assert batch.view_heatmap is not None and batch.view_heatmap.shape == (2, 3, 56 * 56)
    tr.buffer = walks + students
    frozen = tr.model.viewpath.out.weight.clone()
    head = tr.model.heading_head[-1].weight.clone()
    tr.train_steps(2, rng)
    assert torch.equal(tr.model.viewpath.out.weight, frozen) and not torch.equal(tr.model.heading_head[-1].weight, head)
    other = ViewPath(ViewPathConfig(), Vocabulary.build(["another city"]))
    save_viewpath(tmp_path / "other.safetensors", other)
    with pytest.raises(TrainError, match="vocabulary"):
        Trainer(TrainConfig(**{**cfg.to_dict(), "view_path_init": str(tmp_path / "other.safetensors")}), bench=bench)


def test_view_path_as_the_only_view_encoder(tmp_path):
    """view_encoder "viewpath": no Darknet, O_t is the view path's pooled feature map, the policy's decisions
    equal the training forward's on the same views, and a frozen one needs trained weights."""
    from hett_uav.citynav.navmap import NavFrame
    from hett_uav.policy.checkpoint import load_policy, save_checkpoint
    from hett_uav.policy.model import ConfigError, HettBatch, HettConfig, HettModel
    from hett_uav.policy.train import TrainConfig, Trainer, TrainError

    from .conftest import make_obs
    from .fake_city import TINY, make_bench

    torch.manual_seed(0)
    cfg = HettConfig(**TINY, view_path=True, view_encoder="viewpath", view_path_config={"channels": 8})
    model = HettModel(cfg, Vocabulary.build(TEXTS)).eval()
    assert model.darknet is None and not any(k.startswith("darknet.") for k in model.state_dict())
    flops = model.estimate_flops()
    assert flops["darknet"] == 0 and flops["step"] > 0
    path = save_checkpoint(tmp_path / "vp_only.safetensors", model)
    policy = load_policy(path)
    assert policy.model.darknet is None
    frame = NavFrame(0.0, 410.0, 10.0)
    policy.reset(TEXTS[0], [[(0.0, 100.0), (40.0, 100.0), (40.0, 150.0)]], frame=frame)
    poses = [(50.0, 120.0, 60.0, 0.0), (55.0, 121.0, 60.0, 0.3), (58.0, 125.0, 60.0, 0.5)]
    obs = [make_obs(i) for i in range(3)]
    decisions = [policy.step(o, p) for o, p in zip(obs, poses, strict=True)]
    from hett_uav.policy.model import make_batch

    with torch.no_grad():
        b = make_batch(model, [TEXTS[0]], frame.landmark_map([[(0.0, 100.0), (40.0, 100.0), (40.0, 150.0)]],
                                                            cfg.landmark_px)[None],
                       np.stack([o.rgb for o in obs])[None], np.stack([o.depth_m for o in obs])[None],
                       np.stack([frame.pose_features(*p) for p in poses])[None], np.ones((1, 3), bool))
        out = model(b)
    for k, d in enumerate(decisions):
        if d.stop:
            break
        assert d.turn_rad == pytest.approx(float(out.turn_rad[0, k]), abs=1e-4)
        assert d.progress == pytest.approx(float(out.progress[0, k]), abs=1e-4)
    with pytest.raises(ConfigError, match="view_path"):
        HettConfig(**TINY, view_encoder="viewpath")
    with pytest.raises(ConfigError, match="view_encoder"):
        HettConfig(**TINY, view_encoder="resnet")
    with pytest.raises(ValueError, match="encode_visual"):
        model.encode_views(torch.zeros(1, 4, 224, 224))
    with pytest.raises(TrainError, match="view-path-init"):
        Trainer(TrainConfig(out=str(tmp_path / "run"), model={**TINY, "view_path": True, "view_encoder": "viewpath"},
                            progress=False), bench=make_bench())
    assert isinstance(HettBatch, type)


def test_mirror_moves_the_label_with_the_image():
    from hett_uav.policy.viewpath_train import mirror

    g = 56
    view = torch.zeros(1, 1, 2 * g, 2 * g)
    r, c = 10, 40
    view[0, 0, 2 * r: 2 * r + 2, 2 * c: 2 * c + 2] = 1.0
    v, cl = mirror(view, torch.tensor([r * g + c]), g)
    rr, cc = divmod(int(cl[0]), g)
    assert (rr, cc) == (10, 15) and float(v[0, 0, 2 * rr: 2 * rr + 2, 2 * cc: 2 * cc + 2].mean()) == 1.0
    assert int(mirror(view, torch.tensor([-1]), g)[1][0]) == -1


def test_fine_turn_heatmap_flies_towards_the_heatmap_peak():
    """fine_turn="heatmap" replaces the heading readout by the turn to the heatmap's peak cell, and a model
    without a view path refuses it."""
    from hett_uav.citynav.navmap import NavFrame
    from hett_uav.policy.policy import PolicyBatch, PolicyConfig, PolicyInputError

    from .conftest import make_obs
    from .fake_city import TINY

    model = _hett_with_view_path()
    g = model.viewpath.config.grid
    fwd, left = cell_offsets(g)
    peak = g * (g // 4) + (3 * g) // 4  # a quarter down from the top (ahead), a quarter in from the right
    encode = model.encode_visual

    def encode_visual(*args, **kwargs):
        o, logits = encode(*args, **kwargs)
        forced = torch.full_like(logits, -10.0)
        forced[:, peak] = 10.0
        return o, forced

    model.encode_visual = encode_visual
    frame = NavFrame(0.0, 410.0, 10.0)
    lm = [[(0.0, 100.0), (40.0, 100.0), (40.0, 150.0)]]
    turns = {}
    for mode in ("model", "heatmap"):
        cfg = PolicyConfig(fine_turn=mode, coarse_arrive_m=1000.0, stop_threshold=1.0)
        batch = PolicyBatch(model, cfg)
        batch.reset([TEXTS[0]], [lm], [frame])
        d = batch.step([make_obs(0)], [(50.0, 120.0, 60.0, 0.3)])[0]
        assert d.stage == "fine" and d.target_yaw_rad == pytest.approx(math.remainder(0.3 + d.turn_rad, math.tau))
        turns[mode] = d.turn_rad
    want = math.atan2(float(left[peak]), float(fwd[peak]))
    assert want < -0.5  # to the right
    assert turns["heatmap"] == pytest.approx(want, abs=1e-5)
    assert abs(turns["model"] - want) > 1e-3  # the untrained readout says something else
    from hett_uav.policy.model import HettConfig, HettModel

    plain = HettModel(HettConfig(**TINY), Vocabulary.build(TEXTS))
    with pytest.raises(PolicyInputError, match="view path"):
        PolicyBatch(plain, PolicyConfig(fine_turn="heatmap"))
    with pytest.raises(PolicyInputError, match="fine_turn"):
        PolicyConfig(fine_turn="peak")


def test_probe_standard_error_counts_walks_not_states():
    from hett_uav.policy.viewpath_train import clustered_se, error_row

    rng = np.random.default_rng(0)
    v = rng.normal(40.0, 10.0, 50)
    # one state a walk: the ordinary standard error of the mean
    assert clustered_se(v, np.arange(50)) == pytest.approx(v.std(ddof=1) / math.sqrt(50))
    # eight identical states a walk carry one walk's information, not eight
    walks = np.repeat(np.arange(50), 8)
    assert clustered_se(np.repeat(v, 8), walks) == pytest.approx(v.std(ddof=1) / math.sqrt(50))
    assert math.isnan(clustered_se(v, np.zeros(50)))
    row = error_row("val_unseen", np.repeat(v, 8), np.tile(np.arange(8.0) * 2, 50), walks)
    assert row["val_unseen_deg"] == pytest.approx(v.mean())
    assert row["val_unseen_se_deg"] > 0 and row["val_unseen_far_se_deg"] > 0
    assert "val_unseen_se_deg" not in error_row("val_unseen", v, np.full(50, 9.0))
