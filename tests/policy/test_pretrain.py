"""Visual pretraining (colour layout pretext): the targets, a short run that learns them, loading the result."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hett_uav.policy.darknet import Darknet53
from hett_uav.policy.pretrain import (
    PretrainConfig,
    PretrainError,
    colour_layout,
    load_visual_init,
    pretrain,
    sample_poses,
)
from hett_uav.policy.train import TrainConfig, Trainer, TrainError

from .fake_city import TINY, make_bench


def test_colour_layout_hand_made():
    rgb = np.full((1, 224, 224, 3), 100, np.uint8)  # grey: bin (1, 1, 1) = 21 everywhere
    rgb[0, 40:44, 70:73] = (250, 250, 0)  # 12 yellow pixels in cell (1, 2): bin (3, 3, 0) = 60
    rgb[0, 200:202, 10:13] = (0, 0, 250)  # 6 blue pixels in cell (6, 0): below min_pixels 8
    y = colour_layout(torch.from_numpy(rgb), min_pixels=8)
    assert y.shape == (1, 64, 7, 7)
    assert y[0, 21].all()
    assert y[0, 60, 1, 2] == 1 and y[0, 60].sum() == 1
    assert y[0, 3].sum() == 0 and y.sum() == 49 + 1
    with pytest.raises(PretrainError, match="multiple of 32"):
        colour_layout(torch.zeros(1, 100, 100, 3, dtype=torch.uint8))


def test_poses_are_drawn_around_training_episodes_only():
    bench = make_bench()
    tasks = bench.tasks("train_seen")
    poses = sample_poses(tasks, 50, 30.0, np.random.default_rng(0))
    for map_name, (x, y, z, _yaw) in poses:
        near = min(min(np.hypot(x - t.target_xy[0], y - t.target_xy[1]), np.hypot(x - t.start[0], y - t.start[1]))
                   for t in tasks)
        assert map_name == tasks[0].map_name and near <= 30.0 + 1e-6 and z == tasks[0].start[2]


def test_short_pretraining_learns_the_layout_and_training_loads_it(tmp_path):
    torch.set_num_threads(1)
    bench = make_bench()
    out = tmp_path / "vi.safetensors"
    f = pretrain(PretrainConfig(out=str(out), views=64, steps=60, batch_size=8, lr=3e-3, model=TINY, spread_m=40.0),
                 bench=bench, log=None)
    assert f["after"]["val_loss"] < 0.8 * f["before"]["val_loss"], f
    assert json.loads(out.with_suffix(".json").read_text())["after"] == f["after"]
    cfg = TrainConfig(out=str(tmp_path / "run"), iterations=1, episodes_per_iter=2, steps_per_iter=1, batch_size=2,
                      model=TINY, val_episodes=2, progress=False, visual_init=str(out))
    tr = Trainer(cfg, bench=bench)
    net = Darknet53(4, 0.125, (0, 0, 1, 1, 0), 32)
    load_visual_init(net, out)
    for (k, a), b in zip(net.state_dict().items(), tr.model.darknet.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    assert tr._calibrated  # its batch-norm statistics are kept, not recalibrated on random weights
    with pytest.raises(TrainError, match="does not fit"):
        Trainer(TrainConfig(**{**cfg.to_dict(), "model": {**TINY, "visual_channels": 16}}), bench=bench)
