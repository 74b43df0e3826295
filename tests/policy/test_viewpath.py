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
