"""HETT network: shapes, masking, the historical grid against a hand computation, Darknet, text, loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hett_uav.citynav.navmap import FrameError, NavFrame
from hett_uav.policy.darknet import Darknet53, DarknetWeightsError, load_darknet_weights
from hett_uav.policy.model import (
    ConfigError,
    HettBatch,
    HettConfig,
    HettModel,
    HettTargets,
    grid_aggregate,
    grid_cell_ids,
    make_batch,
    preprocess_view,
)
from hett_uav.policy.text import BertTextEncoder, HashedTextEncoder, TextEncoderError, Vocabulary, char_ngram_buckets

from .conftest import INSTRUCTIONS, make_obs, tiny_config

# -- historical grid ------------------------------------------------------------------------------------

def test_grid_aggregate_matches_hand_computation():
    # cell 0 holds m1 = (1, 0), m2 = (0, 1) and a masked-out (not stored) m4; cell 1 holds m3 = (2, 2).
    m = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0], [50.0, -50.0]]])
    cell = torch.tensor([[0, 0, 1, 0]])
    m_mask = torch.tensor([[True, True, True, False]])
    e = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [5.0, 5.0]]])  # the third token is padding
    e_mask = torch.tensor([[True, True, False]])
    f, cell_mask = grid_aggregate(m, cell, m_mask, e, e_mask, n_cells=4)

    a = 1.0 / math.sqrt(2.0)  # m.e / sqrt(D)
    # K columns: token 1 logits (a, 0) over (m1, m2); token 2 logits (0, 2a)
    s1 = math.exp(a) / (math.exp(a) + 1.0)
    s2 = math.exp(2 * a) / (math.exp(2 * a) + 1.0)
    k1 = (s1 + (1.0 - s2)) / 2.0  # mean over the 2 real tokens
    k2 = ((1.0 - s1) + s2) / 2.0
    expected = torch.tensor([[[k1, k2], [2.0, 2.0], [0.0, 0.0], [0.0, 0.0]]])
    assert torch.allclose(f, expected, atol=1e-6)
    assert cell_mask.tolist() == [[True, True, False, False]]
    assert abs(k1 + k2 - 1.0) < 1e-9


def test_grid_cell_ids_rows_from_north_and_border_clamp():
    uv = torch.tensor([[0.0, 0.0], [0.99, 0.0], [0.0, 0.99], [0.5, 0.5], [-0.2, 1.7]])
    assert grid_cell_ids(uv, 5).tolist() == [0, 4, 20, 12, 20]


# -- text --------------------------------------------------------------------------------------------------

def test_vocabulary_json_round_trip_and_unseen_words_encode(vocab):
    again = Vocabulary.from_json(vocab.to_json())
    assert again.words == vocab.words
    enc = HashedTextEncoder(vocab, 16, n_buckets=256)
    tokens = enc.tokenize(["the car", "the zeppelinport", "the zeppelinpark"])
    assert tokens["word_ids"][1, 1].item() == 1  # <unk>
    e, mask = enc(tokens)
    assert e.shape == (3, 2, 16) and mask.all()
    # Unseen words differ from each other (hashed n-grams), and from the bare <unk> vector.
    assert not torch.allclose(e[1, 1], e[2, 1])
    assert char_ngram_buckets("zeppelinport", 256) == char_ngram_buckets("zeppelinport", 256)


def test_vocabulary_bad_json_raises():
    with pytest.raises(TextEncoderError, match="hett-vocab"):
        Vocabulary.from_json({"words": ["a"]})
    with pytest.raises(TextEncoderError, match="duplicate"):
        Vocabulary(["<pad>", "<unk>", "a", "a"])


def test_bert_encoder_without_transformers_names_the_package(monkeypatch, tmp_path):
    monkeypatch.setitem(__import__("sys").modules, "transformers", None)
    with pytest.raises(TextEncoderError, match="transformers"):
        BertTextEncoder(tmp_path)


# -- Darknet ------------------------------------------------------------------------------------------------

def test_full_darknet53_size_and_shape():
    net = Darknet53(4, width=1.0).eval()
    n_backbone = sum(p.numel() for name, p in net.named_parameters() if not name.startswith("neck"))
    assert len(net.backbone_convs()) == 52
    assert 40.5e6 < n_backbone < 40.7e6  # Darknet-53 without its classifier
    assert 41.0e6 < sum(p.numel() for p in net.parameters()) < 41.2e6
    with torch.no_grad():
        assert net(torch.zeros(1, 4, 224, 224)).shape == (1, 512, 7, 7)


def _write_weights(path, net, rng, version=(0, 2, 0), trailing=7):
    parts = [np.array(version, dtype="<i4")]
    parts.append(np.array([12345], dtype="<i8" if version[0] * 10 + version[1] >= 2 else "<i4"))
    expected = []
    for i, layer in enumerate(net.backbone_convs()):
        c_out, c_in, kh, kw = layer.conv.weight.shape
        c_in = 3 if i == 0 else c_in
        bn = rng.random((4, c_out)).astype("<f4") + 0.1
        kernel = rng.standard_normal((c_out, c_in, kh, kw)).astype("<f4")
        parts += [bn.ravel(), kernel.ravel()]
        expected.append((bn, kernel))
    parts.append(np.zeros(trailing, dtype="<f4"))
    path.write_bytes(b"".join(p.tobytes() for p in parts))
    return expected


@pytest.mark.parametrize("version", [(0, 2, 0), (0, 1, 0)])
def test_darknet_weights_loader_reads_file_order(tmp_path, version):
    net = Darknet53(4, width=0.25, depth=(1, 1, 2, 1, 1), out_channels=32)
    path = tmp_path / "net.weights"
    expected = _write_weights(path, net, np.random.default_rng(1), version)
    report = load_darknet_weights(net, path)
    assert report.convs_loaded == len(expected) == 1 + 3 + 3 + 5 + 3 + 3
    assert report.floats_left == 7 and report.images_seen == 12345 and report.version == version
    for i, (layer, (bn, kernel)) in enumerate(zip(net.backbone_convs(), expected, strict=True)):
        assert np.array_equal(layer.bn.bias.detach().numpy(), bn[0])
        assert np.array_equal(layer.bn.weight.detach().numpy(), bn[1])
        assert np.array_equal(layer.bn.running_mean.numpy(), bn[2])
        assert np.array_equal(layer.bn.running_var.numpy(), bn[3])
        if i > 0:  # the stem's 3 file channels of 4 are checked below
            assert np.array_equal(layer.conv.weight.detach().numpy(), kernel)
    stem = net.stem.conv.weight.detach().numpy()
    assert np.array_equal(stem[:, :3], expected[0][1])
    assert np.allclose(stem[:, 3], expected[0][1].mean(axis=1), atol=1e-6)


def test_darknet_weights_loader_rejects_short_or_foreign_file(tmp_path):
    net = Darknet53(4, width=0.25, depth=(1, 1, 1, 1, 1), out_channels=32)
    small = Darknet53(4, width=0.125, depth=(1, 1, 1, 1, 1), out_channels=32)
    path = tmp_path / "small.weights"
    _write_weights(path, small, np.random.default_rng(0), trailing=0)
    with pytest.raises(DarknetWeightsError, match="not a Darknet-53 file of this width/depth"):
        load_darknet_weights(net, path)
    full = tmp_path / "full.weights"
    _write_weights(full, net, np.random.default_rng(0), trailing=0)
    full.write_bytes(full.read_bytes()[:-400])
    with pytest.raises(DarknetWeightsError, match="file ends inside conv"):
        load_darknet_weights(net, full)
    (tmp_path / "junk.weights").write_bytes(b"\xff" * 64)
    with pytest.raises(DarknetWeightsError, match="not a Darknet"):
        load_darknet_weights(net, tmp_path / "junk.weights")
    with pytest.raises(DarknetWeightsError, match="cannot read"):
        load_darknet_weights(net, tmp_path / "missing.weights")


# -- frame ----------------------------------------------------------------------------------------------

def test_nav_frame_units_and_landmark_raster():
    fr = NavFrame(x_min=100.0, y_max=500.0, ground_level_m=5.0)
    assert fr.xy_to_unit(100.0, 500.0) == (0.0, 0.0)
    assert fr.xy_to_unit(305.0, 295.0) == (0.5, 0.5)
    assert fr.unit_to_xy(*fr.xy_to_unit(123.4, 321.0)) == pytest.approx((123.4, 321.0))
    # The west half of the frame as one polygon fills exactly columns 0..7 of a 16 px map.
    lm = fr.landmark_map([[(100.0, 500.0), (305.0, 500.0), (305.0, 90.0), (100.0, 90.0)]], 16)
    assert lm.shape == (16, 16) and lm.dtype == np.float32
    assert lm[:, :8].min() == 1.0 and lm[:, 9:].max() == 0.0
    # A small square in the north-east corner lands in the top-right pixels.
    lm = fr.landmark_map([[(480.0, 490.0), (500.0, 490.0), (500.0, 470.0), (480.0, 470.0)]], 41)
    rows, cols = np.nonzero(lm)
    assert rows.max() <= 3 and cols.min() >= 37
    assert fr.pose_features(305.0, 295.0, 55.0, 0.0).tolist() == pytest.approx([0.5, 0.5, 0.5, 0.0, 1.0])
    with pytest.raises(FrameError, match="polygon 0"):
        fr.landmark_map([[(0.0, 0.0), (1.0, 1.0)]], 16)


# -- the network --------------------------------------------------------------------------------------

def _batch(model: HettModel, b: int, t: int, seed: int = 0) -> tuple[HettBatch, HettTargets]:
    g = torch.Generator().manual_seed(seed)
    obs = [make_obs(seed * 100 + i) for i in range(b * t)]
    rgb = np.stack([o.rgb for o in obs]).reshape(b, t, 224, 224, 3)
    depth = np.stack([o.depth_m for o in obs]).reshape(b, t, 256, 256)
    pose = torch.rand(b, t, 5, generator=g).numpy()
    step_mask = np.ones((b, t), dtype=bool)
    step_mask[-1, -1] = False
    lm = (torch.rand(b, model.config.landmark_px, model.config.landmark_px, generator=g) > 0.8).float().numpy()
    batch = make_batch(model, INSTRUCTIONS[:b], lm, rgb, depth, pose, step_mask)
    assert batch.view.shape == (b, t, 4, 224, 224)
    assert torch.allclose(batch.view[0, 0, 0], torch.from_numpy(rgb[0, 0, :, :, 0]).float() / 255.0)
    ang = torch.rand(b, t, generator=g) * 6 - 3
    targets = HettTargets(torch.rand(b, 2, generator=g), torch.stack([ang.sin(), ang.cos()], -1),
                          torch.rand(b, t, generator=g))
    return batch, targets


@pytest.mark.parametrize("grid,two_stage", [(0, True), (3, True), (5, True), (7, True), (5, False)])
def test_forward_shapes_and_loss(vocab, grid, two_stage):
    torch.manual_seed(0)
    model = HettModel(tiny_config(history_grid=grid, two_stage=two_stage), vocab)
    batch, targets = _batch(model, 2, 3)
    out = model(batch, targets)
    assert out.goal.shape == (2, 3, 2) and out.heading_vec.shape == (2, 3, 2)
    assert out.turn_rad.shape == (2, 3) and out.progress.shape == (2, 3)
    assert ((out.goal >= 0) & (out.goal <= 1)).all() and ((out.progress >= 0) & (out.progress <= 1)).all()
    assert torch.allclose(out.turn_rad, torch.atan2(out.heading_vec[..., 0], out.heading_vec[..., 1]))
    expected = 2.0 * out.loss_terms["goal"] + 1.5 * out.loss_terms["heading"] + 0.1 * out.loss_terms["progress"]
    assert torch.allclose(out.loss, expected)
    out.loss.backward()
    assert model.darknet.stem.conv.weight.grad is not None


def test_history_is_causal(model):
    batch, _ = _batch(model, 2, 3)
    with torch.no_grad():
        before = model(batch)
        batch.view[:, 2] = torch.rand_like(batch.view[:, 2])
        batch.pose[:, 2] = torch.rand_like(batch.pose[:, 2])
        after = model(batch)
    assert torch.allclose(before.goal[:, :2], after.goal[:, :2], atol=1e-6)
    assert torch.allclose(before.progress[:, :2], after.progress[:, :2], atol=1e-6)
    assert not torch.allclose(before.goal[:, 2], after.goal[:, 2], atol=1e-6)


def _decide(model, tokens, view, uv_hist, m_extra=None):
    e, e_mask = model.encode_instruction(tokens)
    v = model.encode_view(view, e, e_mask)
    m = v.unsqueeze(1).repeat(1, uv_hist.shape[1], 1) * torch.linspace(0.5, 1.5, uv_hist.shape[1])[None, :, None]
    m_mask = torch.ones(m.shape[:2], dtype=torch.bool)
    if m_extra is not None:  # padded, not-stored history rows holding garbage
        m = torch.cat([m, m_extra], 1)
        uv_hist = torch.cat([uv_hist, torch.rand(m.shape[0], m_extra.shape[1], 2)], 1)
        m_mask = torch.cat([m_mask, torch.zeros(m_extra.shape[:2], dtype=torch.bool)], 1)
    f, f_mask = model.history_tokens(m, uv_hist, m_mask, e, e_mask)
    lm = torch.zeros(view.shape[0], 1, model.config.landmark_px, model.config.landmark_px)
    lm[:, :, 4:9, 10:20] = 1.0
    lmk = model.encode_landmarks(lm)
    p = model.encode_pose(torch.tensor([[0.3, 0.6, 0.5, 0.0, 1.0]]).expand(view.shape[0], 5))
    return model.decide(e, e_mask, lmk, f, f_mask, v, p), e, e_mask


def test_padding_tokens_and_padded_history_do_not_change_outputs(model):
    short, long = "fly to the car", INSTRUCTIONS[0] + " " + INSTRUCTIONS[1]
    obs = make_obs(3)
    view1 = preprocess_view(torch.from_numpy(obs.rgb[None]), torch.from_numpy(obs.depth_m[None]))
    uv = torch.tensor([[[0.1, 0.1], [0.15, 0.12], [0.7, 0.2]]])
    with torch.no_grad():
        alone, e1, _ = _decide(model, model.text.tokenize([short]), view1, uv)
        padded_tokens = model.text.tokenize([short, long])
        both, e2, mask2 = _decide(model, padded_tokens, view1.repeat(2, 1, 1, 1), uv.repeat(2, 1, 1))
        garbage = torch.full((1, 2, model.config.d_model), 1e3)
        with_pad_hist, _, _ = _decide(model, model.text.tokenize([short]), view1, uv, m_extra=garbage)
    assert mask2[0].sum() == 4 and mask2.shape[1] > 4
    assert torch.allclose(e2[0, 4:], torch.zeros_like(e2[0, 4:]))
    for a, b in ((alone, both), (alone, with_pad_hist)):
        assert torch.allclose(a.goal[0], b.goal[0], atol=1e-5)
        assert torch.allclose(a.progress[0], b.progress[0], atol=1e-5)
        assert torch.allclose(a.heading_vec[0], b.heading_vec[0], atol=1e-5)


def test_empty_history_cells_are_masked(model):
    e = torch.randn(1, 4, model.config.d_model)
    m = torch.randn(1, 2, model.config.d_model)
    uv = torch.tensor([[[0.05, 0.05], [0.95, 0.95]]])  # first and last cell of the 5 x 5 grid
    f, f_mask = model.history_tokens(m, uv, torch.ones(1, 2, dtype=torch.bool), e, torch.ones(1, 4, dtype=torch.bool))
    assert f.shape == (1, 25, model.config.d_model)
    assert f_mask[0].nonzero().flatten().tolist() == [0, 24]


def test_tiny_optimisation_lowers_the_loss(vocab):
    torch.manual_seed(0)
    model = HettModel(tiny_config(history_grid=3), vocab)
    batch, targets = _batch(model, 2, 2, seed=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        out = model(batch, targets)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(out.loss.item())
    assert losses[-1] < 0.3 * losses[0], losses


def test_config_round_trip_and_errors():
    cfg = HettConfig.paper(history_grid=7)
    assert HettConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.darknet_width == 1.0 and cfg.visual_channels == 512
    with pytest.raises(ConfigError, match="unknown config fields"):
        HettConfig.from_dict({**cfg.to_dict(), "n_embd": 3})
    with pytest.raises(ConfigError, match="divisible"):
        HettConfig(d_model=30, n_head=4)


def test_param_and_flop_counts(model):
    assert model.num_params() > model.num_params(exclude_darknet=True) > 0
    flops = model.estimate_flops()
    assert flops["step"] > flops["darknet"] > 0 and flops["reset"] > 0
