"""The evaluation's faster paths give the bits of the plain computation: the last transformer block over the
query rows only, the exact 2 x 2 area pool, the view path's pixel stages a few views at a time. The published
rows (docs/results.md) were flown before these paths existed; a change of one bit can move an episode. The
paths run at one torch thread (`exact_shortcuts`), as `hett-uav eval` and its workers do."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from hett_uav.policy import model as model_mod, viewpath as vp_mod
from hett_uav.policy.model import HettConfig, HettModel, Transformer
from hett_uav.policy.text import Vocabulary
from hett_uav.policy.viewpath import ViewPath, ViewPathConfig, area_halve, exact_shortcuts

TEXTS = ["the red car east of the hall", "a blue roof beside a white van", "the grey car in the second row"]


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def transformer():
    torch.manual_seed(0)
    return Transformer(HettConfig()).eval()  # the shipped default's sizes: d_model 128, 4 heads, 2 layers


def _rows_cases():
    g = torch.Generator().manual_seed(1)
    for b in (1, 2, 3, 5, 16):
        for t in (6, 41):
            x = torch.randn(b, t, 128, generator=g)
            mask = torch.rand(b, t, generator=g) > 0.3
            mask[:, :3] = True
            yield x, mask


def test_transformer_rows_are_the_full_outputs_bit_for_bit(transformer):
    with torch.inference_mode():
        for x, mask in _rows_cases():
            full = transformer(x, mask)
            for rows in (1, 2, 3):
                assert torch.equal(transformer(x, mask, rows=rows), full[:, :rows]), (x.shape, rows)


def test_transformer_rows_need_the_minimum_gemm_rows(transformer, monkeypatch):
    """Without MIN_GEMM_ROWS a one-episode batch's last block takes BLAS's small path and rounds differently:
    the guard is what keeps the bits (if this starts passing with the guard off, the guard is no longer needed)."""
    monkeypatch.setattr(model_mod, "MIN_GEMM_ROWS", 1)
    with torch.inference_mode():
        differs = [not torch.equal(transformer(x, m, rows=1), transformer(x, m)[:, :1])
                   for x, m in _rows_cases() if x.shape[0] == 1]
    assert any(differs)


def test_shortcuts_only_outside_autograd_on_one_thread():
    with torch.inference_mode():
        assert exact_shortcuts()
        torch.set_num_threads(2)  # the products split rows between threads by size: the plain path
        assert not exact_shortcuts()
    torch.set_num_threads(1)
    assert torch.is_grad_enabled() and not exact_shortcuts()


def test_transformer_rows_keep_autograd_on_the_full_block(transformer):
    x = torch.randn(2, 9, 128, requires_grad=True)
    mask = torch.ones(2, 9, dtype=torch.bool)
    out = transformer(x, mask, rows=2)
    assert out.shape == (2, 2, 128)
    out.sum().backward()
    assert x.grad is not None and torch.equal(out.detach(), transformer(x, mask)[:, :2].detach())


def test_area_halve_is_adaptive_avg_pool_bit_for_bit():
    g = torch.Generator().manual_seed(2)
    for scale in (1.0, 200.0, 1e-3):
        x = (torch.rand(3, 4, 224, 224, generator=g) - 0.3) * scale
        assert torch.equal(area_halve(x, 112), F.adaptive_avg_pool2d(x, 112))
        assert torch.equal(area_halve(x[:, 3:], 112), F.adaptive_avg_pool2d(x[:, 3:], 112))
    y = torch.rand(1, 1, 224, 224, generator=g)
    assert torch.equal(area_halve(y, 100), F.adaptive_avg_pool2d(y, 100))  # not a halving: the pool itself


@pytest.mark.parametrize("cue_channels", [False, True])
def test_view_path_in_chunks_is_one_batch_bit_for_bit(cue_channels, monkeypatch):
    torch.manual_seed(3)
    net = ViewPath(ViewPathConfig(cue_channels=cue_channels), Vocabulary.build(TEXTS)).eval()
    torch.nn.init.normal_(net.film.weight, std=0.05)  # zero-initialised: give the conditioning a say
    texts = [TEXTS[i % 3] for i in range(7)]  # an odd batch: the last chunk is short
    view = torch.rand(7, 4, 112, 112)
    with torch.inference_mode():
        chunked = net.forward_maps(view, net.tokenize(texts))
        monkeypatch.setattr(vp_mod, "VIEW_CHUNK", 64)
        whole = net.forward_maps(view, net.tokenize(texts))
    assert torch.equal(chunked[0], whole[0]) and torch.equal(chunked[1], whole[1])


def test_hett_encode_visual_in_chunks_is_one_batch_bit_for_bit(monkeypatch):
    from .fake_city import TINY

    torch.manual_seed(4)
    cfg = HettConfig(**TINY, view_path=True, view_encoder="viewpath", view_path_config={"cue_channels": True})
    model = HettModel(cfg, Vocabulary.build(TEXTS)).eval()
    tokens = model.tokenize([TEXTS[i % 3] for i in range(5)])
    view, alt_m = torch.rand(5, 4, 224, 224), torch.tensor([40.0, 55.0, 61.0, 70.0, 100.0])
    with torch.inference_mode():
        chunked = model.encode_visual(view, alt_m, tokens)
        monkeypatch.setattr(vp_mod, "VIEW_CHUNK", 64)
        whole = model.encode_visual(view, alt_m, tokens)
    assert torch.equal(chunked[0], whole[0]) and torch.equal(chunked[1], whole[1])
